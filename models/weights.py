"""Where the project's trained weights live, and loading them without surprises.

A method that needs a weight file that is not there is an error that says so; it never falls
back to a randomly initialised network.

A weights folder may hold this project's files (``car_hynet.pt``, ``gims_matcher.pt``) or the
authors' released ones (``car_hynet.pth``, ``gims_minloss_L.pt``; converted on load by
models/reference_checkpoints.py). Rule, per network: this project's file comes first; the
authors' is used when it is the only one (``resolve_weight_file``; runs print what they loaded
and a notice for a file that was ignored).
"""
from __future__ import annotations

import pickle
import re
from dataclasses import dataclass
from pathlib import Path

import torch

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
CARHYNET_FILE = "car_hynet.pt"
GNN_MATCHER_FILE = "gims_matcher.pt"
AUTHORS_CARHYNET_FILE = "car_hynet.pth"       # the authors' CAR_HyNet state_dict
AUTHORS_MATCHER_FILE = "gims_minloss_L.pt"    # the authors' GMatcher training checkpoint
# network -> (this project's file, the authors' file), in the order they are looked for
WEIGHT_FILES = {"carhynet": (CARHYNET_FILE, AUTHORS_CARHYNET_FILE),
                "gnn": (GNN_MATCHER_FILE, AUTHORS_MATCHER_FILE)}
TRUST_FLAG = "--trust_checkpoint"


class WeightsNotFoundError(FileNotFoundError):
    """A method needs a weight file that is missing (training is `train.py`'s job)."""


class CheckpointFormatError(ValueError):
    """A weight file that cannot be used as it is (one line, naming the key or the reason)."""


class PairingWarning(UserWarning):
    """A matcher loaded with a CAR-HyNet other than the one it was trained on."""


class UntrustedCheckpointError(CheckpointFormatError):
    """A file that holds Python objects beyond tensors, loaded without --trust_checkpoint."""


@dataclass(frozen=True)
class WeightFile:
    """The file a network is loaded from; ``ignored``: the other format's file beside it."""

    kind: str                     # 'carhynet' | 'gnn'
    path: Path
    authors: bool                 # found under the authors' file name
    ignored: Path | None = None


def resolve_weight_file(kind: str, weights_dir: str | Path | None = None) -> WeightFile:
    """This project's file for ``kind`` if the folder has it, else the authors' one."""
    folder = weights_folder(weights_dir)
    ours, theirs = (folder / name for name in WEIGHT_FILES[kind])
    if ours.is_file():
        return WeightFile(kind, ours, False, theirs if theirs.is_file() else None)
    if theirs.is_file():
        return WeightFile(kind, theirs, True)
    raise WeightsNotFoundError(
        f"weight file {ours} not found (nor the authors' {theirs.name}): train it with "
        f"train.py (see weights/README.md) or pass --weights DIR")


def weights_folder(weights_dir: str | Path | None = None, flag: str = "--weights") -> Path:
    """The weights folder (default ``weights/``); a file given for it is refused by name, since
    ``--weights weights/car_hynet.pt`` otherwise reads as a missing weights/car_hynet.pt/..."""
    folder = Path(weights_dir or WEIGHTS_DIR)
    if folder.is_file():
        raise WeightsNotFoundError(f"{folder} is a file; {flag} takes the folder that holds "
                                   f"the weight files (car_hynet.pt, gims_matcher.pt)")
    return folder


# How the safe unpickler names an object it will not build (torch 2.2 ... 2.6 wordings), as
# opposed to bytes that are no pickle at all.
_REFUSED_OBJECT = re.compile(r"unsupported (class|global)|unrecognized function|allowed global|"
                             r"can only build", re.IGNORECASE)


def _one_line(exc: Exception) -> str:
    text = " ".join(str(exc).split())
    return f"{exc.__class__.__name__}: {text[:200]}"


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu",
                    trust_checkpoint: bool = False):
    """Read a weight file: tensors and plain data only, unless ``trust_checkpoint``.

    torch.load(weights_only=True) first. A file it refuses because it holds other Python
    objects (the authors' checkpoint may: NumPy scalars in its optimiser state) is an
    UntrustedCheckpointError naming --trust_checkpoint; with ``trust_checkpoint`` such a file is
    unpickled fully, which can run code from it: only for files the user trusts. A corrupt or
    truncated file is a ValueError 'cannot read weight file ...'.
    """
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as exc:
        reason = " ".join(str(exc).rsplit("error:", 1)[-1].split())[:120]
        if not _REFUSED_OBJECT.search(str(exc)):   # e.g. "Unsupported operand": not a pickle
            # torch's message opens with advice on weights_only=False, which is neither the
            # cause nor this CLI's flag: keep the cause it ends with.
            raise ValueError(f"cannot read weight file {path}: not a PyTorch weight file "
                             f"({reason})") from None
        if not trust_checkpoint:
            reason = reason or "objects beyond tensors"
            raise UntrustedCheckpointError(
                f"{path} holds Python objects beyond tensors ({reason}), which the safe loader "
                f"refuses; if you trust this file, pass {TRUST_FLAG} (Python: "
                f"trust_checkpoint=True) to unpickle it fully") from None
    except Exception as exc:  # corrupt, truncated, or not a torch file
        # torch's own words for a cut-off file are bare ("EOFError", "Invalid argument").
        raise ValueError(f"cannot read weight file {path}: truncated, corrupt or not a "
                         f"PyTorch weight file ({_one_line(exc).rstrip(': ')})") from None
    try:  # reached only for a refused file the user trusts
        return torch.load(path, map_location=device, weights_only=False)
    except Exception as exc:
        raise ValueError(f"cannot read weight file {path}: {_one_line(exc)}") from None


def load_carhynet(weights_dir: str | Path | None = None, device: str = "cpu",
                  trust_checkpoint: bool = False):
    """CAR-HyNet from a weights folder (fp32 on ``device``, eval mode; on the CPU in
    models.carhynet.cpu_inference_layout).

    This project's car_hynet.pt, else the authors' car_hynet.pth (same keys; loaded strictly,
    see models/reference_checkpoints.py). ``model.meta`` says which ('format', 'weights').
    """
    from models.reference_checkpoints import load_carhynet_file

    found = resolve_weight_file("carhynet", weights_dir)
    model = load_carhynet_file(found.path, load_checkpoint(found.path, "cpu", trust_checkpoint))
    if found.ignored:
        model.meta["ignored"] = str(found.ignored)
    from models.carhynet import cpu_inference_layout
    model = model.to(device).eval()
    return cpu_inference_layout(model) if torch.device(device).type == "cpu" else model


def carhynet_sha1(weights_dir) -> str | None:
    """sha1 of this project's CAR-HyNet file in ``weights_dir``: the stamp matcher files, runs
    and pair caches record of the network they were trained on. None when the folder holds
    none (the authors' car_hynet.pth, say)."""
    path = Path(weights_dir) / CARHYNET_FILE
    if not path.is_file():
        return None
    from common.fingerprints import file_sha1    # memoised: one read per file and version
    return file_sha1(path)


def pairing_warning(carhynet, gnn) -> str | None:
    """A one-line warning when a matcher is used with a CAR-HyNet it was not trained on.

    This project's matcher files record the sha1 of the car_hynet.pt they were trained and
    validated with (``meta['carhynet_sha1']``); its scores are fitted to that descriptor
    space. None when they agree, or when either side does not say (a network built in code, or
    the authors' files, which record nothing).
    """
    want = (getattr(gnn, "meta", None) or {}).get("carhynet_sha1")
    source = (getattr(carhynet, "meta", None) or {}).get("source")
    if not want or not source or not Path(source).is_file():
        return None
    from common.fingerprints import file_sha1
    have = file_sha1(source)
    if have == want:
        return None
    return (f"the matcher was trained on CAR-HyNet {want[:12]}, but {source} is {have[:12]}: "
            f"its scores are fitted to other descriptors (ship and load the two files together)")


def non_finite_key(state) -> str | None:
    """The first floating tensor of a state_dict holding NaN or inf (an fp16 export that
    overflowed, say: such a network matches nothing), or None."""
    return next((k for k, v in state.items() if isinstance(v, torch.Tensor)
                 and v.is_floating_point() and not torch.isfinite(v).all()), None)


def atomic_torch_save(obj, path: str | Path) -> None:
    """torch.save without ever leaving a half-written file (temporary file, then rename)."""
    from common.atomic_files import atomic_write

    def save(tmp):
        try:
            torch.save(obj, tmp)
        except RuntimeError as exc:   # its zip writer's words for a full disk or a lost file
            if "write" not in str(exc).lower():
                raise
            raise OSError(f"cannot write {path}: {_one_line(exc)} (is the disk full?)") from exc
    atomic_write(path, save)


def half_state(state: dict) -> dict:
    """fp16 copy of a state_dict's floating tensors (for shipped weight files)."""
    return {k: (v.half() if v.is_floating_point() else v).detach().cpu() for k, v in state.items()}


def save_carhynet(model, path: str | Path, meta: dict | None = None, half: bool = True) -> None:
    """Write {'model': state_dict (fp16 floats unless half=False), 'meta': meta} atomically."""
    state = half_state(model.state_dict()) if half else model.state_dict()
    atomic_torch_save({"model": state, "meta": dict(meta or {})}, path)

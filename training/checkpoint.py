"""Training checkpoints: full state (model, optimiser, schedule, step, RNG) and the safe
loading of it (written by training/loop.py with models.weights.atomic_torch_save)."""
from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import torch

from models.weights import UntrustedCheckpointError
from models.weights import load_checkpoint as load_weight_file


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (corrupt, truncated, another model)."""


def plain_args(args: dict) -> dict:
    """Run arguments as plain values (paths and other objects as strings, sequences as lists of
    strings), so checkpoints and weight files holding them load with weights_only=True."""
    def plain(v):
        if isinstance(v, (bool, int, float, str, type(None))):
            return v
        return [str(x) for x in v] if isinstance(v, (list, tuple)) else str(v)
    return {k: plain(v) for k, v in args.items()}


def rng_state() -> dict:
    """The three generators' states as tensors, lists and numbers only, so a checkpoint that
    holds them still loads with torch.load(weights_only=True) (e.g. for --init)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    return {"torch": torch.get_rng_state(),
            "numpy": [name, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss),
                      float(cached)],
            "python": [version, list(internal), gauss_next]}


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    keys = keys.numpy() if isinstance(keys, torch.Tensor) else np.asarray(keys)
    np.random.set_state((name, keys.astype(np.uint32), pos, has_gauss, cached))
    version, internal, gauss_next = state["python"]
    random.setstate((version, tuple(internal), gauss_next))


def remove_stale_temporaries(folder: str | Path) -> list[Path]:
    """Delete the temporaries a killed save left in a run folder (``.last.pt.<random>.pt``;
    see common.atomic_files.atomic_write) and return them: the run's only writer is starting, so none
    is in use, and each is a half-written copy of a checkpoint (147 MB for the matcher)."""
    stale = [p for name in ("last.pt", "best.pt") for p in Path(folder).glob(f".{name}.*.pt")]
    for path in stale:
        path.unlink(missing_ok=True)
    return stale


def _read(path: Path, trust: bool):
    """The file's object, through the weights' safe loader: a run checkpoint is tensors and
    plain data (rng_state, plain_args), so a file holding other objects is refused unless
    ``trust`` (--trust_checkpoint), as an --init file is; unpickling it fully could run its
    code. Raises CheckpointError in one line."""
    try:
        return load_weight_file(path, "cpu", trust_checkpoint=trust)
    except UntrustedCheckpointError as exc:
        raise CheckpointError(f"checkpoint {exc}") from None
    except (ValueError, OSError) as exc:
        reason = str(exc).split(f"{path}: ", 1)[-1]     # the loader's words name the file too
        raise CheckpointError(f"checkpoint {path} is unreadable ({reason}); delete it or resume "
                              f"from another one") from None


def load(path: str | Path, model_name: str, trust: bool = False) -> dict:
    """A run checkpoint (last.pt / best.pt) of ``model_name``; CheckpointError otherwise."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    ckpt = _read(path, trust)
    if not isinstance(ckpt, dict) or ckpt.get("model_name") != model_name:
        raise CheckpointError(f"checkpoint {path} is not a {model_name} training checkpoint")
    return ckpt


# Flags added after runs were recorded without them, by model, with the value such a run used:
# its record reads as if it had named that value, so a resume keeps it (and refuses another).
VALUES_BEFORE_THE_FLAG = {"carhynet": {"hynet_form": "normalised"}}


def with_flag_history(recorded: dict | None) -> dict | None:
    """A run's recorded arguments with VALUES_BEFORE_THE_FLAG filled in where it predates a
    flag; None stays None."""
    if recorded is None:
        return None
    older = VALUES_BEFORE_THE_FLAG.get(recorded.get("model"), {})
    return {**older, **recorded}


def recorded_args(path: str | Path, trust: bool = False) -> dict | None:
    """The run arguments a checkpoint recorded, with its ``model_name`` as ``model``; None
    when the file is absent, unreadable, refused by the safe loader or records none (``load``
    then says which)."""
    try:
        ckpt = _read(Path(path), trust)
    except CheckpointError:
        return None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("args"), dict):
        return None
    return with_flag_history({**ckpt["args"],
                              "model": ckpt.get("model_name", ckpt["args"].get("model"))})


def model_state(ckpt: dict, path: str | Path, average: bool = False) -> dict:
    """The model's state_dict in a loaded checkpoint (its weight average first when
    ``average`` and it has one), or CheckpointError naming ``path`` (not a KeyError)."""
    state = (ckpt.get("ema") if average else None) or ckpt.get("model")
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} holds no model state")
    return state

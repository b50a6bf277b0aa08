"""The device run's weights in parts small enough for the device tool to return (at most
16 MiB a file), and `device_run join` (here): the parts back into one weight file."""
from __future__ import annotations

import shutil
from pathlib import Path

from training.device.pack import check_output_dir

PART_BYTES = 15 * 2 ** 20          # the device tool returns files of at most 16 MiB


def save_parts(model, out: Path, tag: str, meta: dict) -> list[str]:
    """fp16 state of ``model`` in parts of at most PART_BYTES each: out/matcher_TAG.partK.pt."""
    from models.weights import atomic_torch_save, half_state
    state = half_state(model.state_dict())
    parts, current, size = [], {}, 0
    for key, tensor in state.items():
        nbytes = tensor.numel() * tensor.element_size()
        if current and size + nbytes > PART_BYTES:
            parts.append(current)
            current, size = {}, 0
        current[key] = tensor
        size += nbytes
    parts.append(current)
    names = []
    for k, part in enumerate(parts):
        name = f"matcher_{tag}.part{k}.pt"
        # atomic: an error or Ctrl-C mid-save leaves neither a half part nor its temporary file
        atomic_torch_save({"config": model.config.to_dict(), "model": part, "meta": meta,
                           "part": k, "parts": len(parts), "keys": len(state)}, out / name)
        names.append(name)
    return names


def join(parts_dir: Path, tag: str, output: Path, carhynet_weights: str | None) -> Path:
    """matcher_TAG.part*.pt of ``parts_dir`` -> ``output``/gims_matcher.pt (fp16, this
    project's weight-file format), with a copy of the CAR-HyNet it was trained on beside it so
    that the folder is an evaluate.py --weights folder. Refuses an incomplete or mixed set, or
    a part that is not one; every input is checked before anything is written."""
    from models.gnn_matcher import save_gnn_matcher
    check_output_dir(output, "--output")
    carhynet = Path(carhynet_weights) / "car_hynet.pt" if carhynet_weights else None
    if carhynet is not None and not carhynet.is_file():
        raise FileNotFoundError(f"--carhynet_weights: no {carhynet} to copy beside the matcher "
                                f"(pass --carhynet_weights '' to skip the copy)")
    files = sorted(parts_dir.glob(f"matcher_{tag}.part*.pt"))
    if not files:
        raise FileNotFoundError(f"no matcher_{tag}.part*.pt in {parts_dir}")
    loaded = [load_part(f) for f in files]
    expected = loaded[0]["parts"]
    first = loaded[0]["meta"]
    # The same step of the same command: two runs saved at equal step counts mixed otherwise.
    if sorted(p["part"] for p in loaded) != list(range(expected)) or \
            any(p["parts"] != expected or p["meta"].get("step") != first.get("step")
                or p["meta"].get("command") != first.get("command") for p in loaded):
        raise ValueError(f"{parts_dir}: matcher_{tag} parts are incomplete or from different "
                         f"saves ({[f.name for f in files]})")
    state = {k: v for p in loaded for k, v in p["model"].items()}
    if len(state) != loaded[0]["keys"]:
        raise ValueError(f"{parts_dir}: matcher_{tag} parts hold {len(state)} of "
                         f"{loaded[0]['keys']} tensors")
    model = matcher_from_parts(loaded[0]["config"], state, f"{parts_dir}: matcher_{tag} parts")
    extra = joined_meta(loaded[0]["meta"], carhynet, f"{parts_dir}: matcher_{tag}")
    target = output / "gims_matcher.pt"
    if carhynet is not None and (output / "car_hynet.pt").exists() and \
            (output / "car_hynet.pt").samefile(carhynet):
        carhynet = None      # already beside it (it failed after writing the matcher)
    output.mkdir(parents=True, exist_ok=True)
    save_gnn_matcher(model, target, extra, half=True)
    if carhynet is not None:
        shutil.copy2(carhynet, output / "car_hynet.pt")
    return target


def joined_meta(meta: dict, carhynet: Path | None, what: str) -> dict:
    """The joined file's meta: the run's step and command, and the sha1 of the CAR-HyNet the
    parts were trained on (match.py and evaluate.py check the one beside the matcher against
    it). ValueError when ``carhynet``, the file to be copied beside it, is another one."""
    from common.fingerprints import file_sha1
    extra = {"device_run": {"step": meta.get("step"), "command": meta.get("command")}}
    trained_on = meta.get("carhynet_sha1")      # parts saved before it was recorded: unknown
    beside = file_sha1(carhynet) if carhynet is not None else None
    if trained_on and beside and beside != trained_on:
        raise ValueError(f"{what} was trained on another CAR-HyNet ({trained_on[:12]}) than "
                         f"{carhynet} ({beside[:12]}): pass --carhynet_weights the folder it "
                         f"was trained with")
    if trained_on or beside:
        extra["carhynet_sha1"] = trained_on or beside
    return extra


# What save_parts writes in each part, and the type join relies on.
PART_FIELDS = {"config": dict, "model": dict, "meta": dict, "part": int, "parts": int,
               "keys": int}


def load_part(path: Path) -> dict:
    """One part file; a ValueError naming it when it is truncated, not a torch file, or not
    a part (a download cut short must be a line, not a traceback)."""
    from models.weights import load_checkpoint
    part = load_checkpoint(path, "cpu")          # ValueError naming the file if unreadable
    if not isinstance(part, dict) or \
            any(not isinstance(part.get(k), t) for k, t in PART_FIELDS.items()):
        raise ValueError(f"{path} is not a matcher part (expected a dict with "
                         f"{', '.join(PART_FIELDS)})")
    return part


def matcher_from_parts(config: dict, state: dict, what: str):
    """The matcher of a part set's config and joined state, checked key by key and shape by
    shape (``check_state``): a ValueError starting with ``what`` otherwise."""
    from models.gnn_matcher import GNNMatcher
    from models.reference_checkpoints import check_state
    try:
        model = GNNMatcher(dict(config, sage_backend="auto"))   # here DGL may run it
        model.load_state_dict(check_state(state, model.state_dict(), "GNN matcher"))
    except (TypeError, ValueError) as exc:     # unknown config keys; key or shape mismatch
        raise ValueError(f"{what}: {exc}") from None
    return model

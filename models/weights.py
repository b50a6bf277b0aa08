"""Where the project's trained weights live, and loading them without surprises.

A method that needs a weight file that is not there is an error that says so; it never falls
back to a randomly initialised network.
"""
from __future__ import annotations

from pathlib import Path

import torch

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
CARHYNET_FILE = "car_hynet.pt"
GNN_MATCHER_FILE = "gims_matcher.pt"


class WeightsNotFoundError(FileNotFoundError):
    """A method needs a weight file that is missing (training is `train.py`'s job)."""


def weight_path(name: str, weights_dir: str | Path | None = None) -> Path:
    path = Path(weights_dir or WEIGHTS_DIR) / name
    if not path.is_file():
        raise WeightsNotFoundError(
            f"weight file {path} not found: train it with train.py (see weights/README.md) "
            f"or pass --weights DIR")
    return path


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> dict:
    """Load a checkpoint dict saved by this project (tensors and plain data only)."""
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # corrupt, truncated, or not a torch file
        raise ValueError(f"cannot read weight file {path}: {exc.__class__.__name__}: {exc}") from exc


def load_carhynet(weights_dir: str | Path | None = None, device: str = "cpu"):
    """The shipped CAR-HyNet (fp32 on ``device``, eval mode)."""
    from models.carhynet import CARHyNet

    ckpt = load_checkpoint(weight_path(CARHYNET_FILE, weights_dir), device)
    state = ckpt.get("model", ckpt)
    model = CARHyNet()
    model.load_state_dict({k: v.float() for k, v in state.items()})
    return model.to(device).eval()


def atomic_torch_save(obj, path: str | Path) -> None:
    """torch.save without ever leaving a half-written file (temporary file, then rename)."""
    from matching.io import atomic_write
    atomic_write(path, lambda tmp: torch.save(obj, tmp))


def half_state(state: dict) -> dict:
    """fp16 copy of a state_dict's floating tensors (for shipped weight files)."""
    return {k: (v.half() if v.is_floating_point() else v).detach().cpu() for k, v in state.items()}


def save_carhynet(model, path: str | Path, meta: dict | None = None, half: bool = True) -> None:
    """Write {'model': state_dict (fp16 floats unless half=False), 'meta': meta} atomically."""
    state = half_state(model.state_dict()) if half else model.state_dict()
    atomic_torch_save({"model": state, "meta": dict(meta or {})}, path)

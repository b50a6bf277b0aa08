"""Training checkpoints: atomic writes, full state (model, optimiser, schedule, step, RNG)."""
from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import torch

from models.weights import atomic_torch_save as atomic_save  # noqa: F401 (re-exported)


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (corrupt, truncated, another model)."""


def rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
            "python": random.getstate()}


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def load(path: str | Path, model_name: str) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise CheckpointError(f"checkpoint {path} is unreadable ({exc.__class__.__name__}); "
                              f"delete it or resume from another one") from None
    if not isinstance(ckpt, dict) or ckpt.get("model_name") != model_name:
        raise CheckpointError(f"checkpoint {path} is not a {model_name} training checkpoint")
    return ckpt

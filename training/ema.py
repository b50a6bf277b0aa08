"""An exponential moving average of the model's weights (``train.py --ema DECAY``).

The authors' training code carries yolov5's weight average, switched off in their config
(reference-implementation.md §4.5): after every optimiser step

    average = d · average + (1 − d) · weights,   d = decay · (1 − exp(−updates / tau)),

and their loader prefers the average (``ckpt['ema']``) to the weights. With ``tau`` = 0 the ramp is
left out (d = decay from the first step), so the average begins at the run's start and leaves it
slowly, over about 1 / (1 − decay) steps; the ramp (their tau is 4,000) makes the first averages
follow the weights instead.

Why it is here: on this machine one step is one pair, and the per-pair gradients at the
descriptor-preserving start are nearly orthogonal (weights/EXPERIMENTS.md), so each step is mostly
pair-specific noise. Averaging the weights along the run averages that noise out of the
validated model, where a smaller learning rate would also slow the part the pairs agree on.

Floating-point tensors of the state (parameters and BatchNorm statistics) are averaged; the
others (``num_batches_tracked``) are copied.
"""
from __future__ import annotations

import copy
import math

import torch


class WeightAverage:
    """``model``: the average, a frozen copy in eval mode, validated in the run's place."""

    def __init__(self, model: torch.nn.Module, decay: float, tau: float = 0.0):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"the weight average's decay must be in [0, 1), got {decay}")
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.decay, self.tau, self.updates = float(decay), float(tau), 0

    def factor(self) -> float:
        """d of the next update (the share the average keeps)."""
        if self.tau > 0:
            return self.decay * (1.0 - math.exp(-(self.updates + 1) / self.tau))
        return self.decay

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        d = self.factor()
        current = model.state_dict()
        for name, avg in self.model.state_dict().items():
            now = current[name].detach()
            if avg.dtype.is_floating_point:
                avg.mul_(d).add_(now.to(avg.dtype), alpha=1.0 - d)
            else:
                avg.copy_(now)
        self.updates += 1

    def state(self) -> dict:
        """What a checkpoint keeps: the average under 'ema' (the key the authors' checkpoints
        and every loader here prefer) and its update count."""
        return {"ema": self.model.state_dict(), "ema_updates": self.updates}

    def load(self, ckpt: dict, model: torch.nn.Module) -> None:
        """The average a resumed checkpoint holds; one from a run without it starts at the
        resumed weights."""
        if ckpt.get("ema") is not None:
            self.model.load_state_dict(ckpt["ema"])
            self.updates = int(ckpt.get("ema_updates", 0))
        else:
            self.model.load_state_dict(model.state_dict())
            self.updates = 0

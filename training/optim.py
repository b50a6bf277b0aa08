"""The reference optimiser: Adam, weight decay on conv/linear weights only, linear warm-up."""
from __future__ import annotations

import math

import torch
from torch import nn


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """Weights of conv/linear layers decay; biases, norm parameters and scalars do not."""
    decay, no_decay = [], []
    for module in model.modules():
        for name, p in module.named_parameters(recurse=False):
            if not p.requires_grad:
                continue
            is_weight = name == "weight" and isinstance(module, (nn.Conv1d, nn.Conv2d, nn.Linear))
            (decay if is_weight else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay},
            {"params": no_decay, "weight_decay": 0.0}]


OPTIMIZERS = ("adam", "adam_fanin", "sgd")


def fan_in_groups(model: nn.Module, lr: float, weight_decay: float) -> list[dict]:
    """One group per conv/linear weight with lr / fan_in (muP's rule for Adam on hidden
    layers); every other parameter (biases, norms, bin score) at lr.

    Why: Adam moves each weight by about lr whatever its gradient's size, so a layer whose
    inputs are all non-negative (post-ReLU) shifts each output channel by ~lr * fan_in * mean
    input per step, the same for every keypoint. Dividing by fan_in keeps that shift ~lr.
    """
    groups, rest = [], []
    for module in model.modules():
        for name, p in module.named_parameters(recurse=False):
            if not p.requires_grad:
                continue
            if name == "weight" and isinstance(module, (nn.Conv1d, nn.Conv2d, nn.Linear)):
                fan_in = p[0].numel()
                groups.append({"params": [p], "lr": lr / fan_in, "weight_decay": weight_decay})
            else:
                rest.append(p)
    return groups + [{"params": rest, "lr": lr, "weight_decay": 0.0}]


def make_optimizer(model: nn.Module, lr: float, weight_decay: float,
                   kind: str = "adam") -> torch.optim.Optimizer:
    """'adam': the reference's Adam (decay on conv/linear weights only); 'adam_fanin': Adam
    with lr / fan_in per weight (``fan_in_groups``); 'sgd': SGD with Nesterov momentum 0.9,
    whose steps follow the gradient's size instead of its sign."""
    if kind == "adam":
        return torch.optim.Adam(param_groups(model, weight_decay), lr=lr, betas=(0.9, 0.999))
    if kind == "adam_fanin":
        return torch.optim.Adam(fan_in_groups(model, lr, weight_decay), lr=lr, betas=(0.9, 0.999))
    if kind == "sgd":
        return torch.optim.SGD(param_groups(model, weight_decay), lr=lr, momentum=0.9,
                               nesterov=True)
    raise ValueError(f"unknown optimiser {kind!r} (one of {', '.join(OPTIMIZERS)})")


def lr_factor(step: int, warmup: int, total: int, schedule: str) -> float:
    """'constant': warm-up then flat (the reference); 'cosine': warm-up then cosine to 0."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    if schedule == "cosine" and total > warmup:
        progress = min(1.0, (step - warmup) / max(1, total - warmup))
        return 0.5 * (1 + math.cos(math.pi * progress))
    return 1.0


def make_scheduler(opt, warmup: int, total: int, schedule: str):
    return torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, warmup, total, schedule))

"""HyNet's hybrid similarity triplet loss (Tian et al., NeurIPS 2020), for CAR-HyNet.

For unit descriptors x, y with inner product s = x.y and L2 distance d = sqrt(2 - 2s), the
hybrid similarity is s_H = (alpha * s - d) / (alpha + 2), in [-1, 1]. With a batch of P positive
pairs (a_i, p_i), the hardest in-batch negative of each pair is the closest non-matching
descriptor to a_i or p_i (by L2), and the loss is

    mean_i max(0, margin + s_H(hardest negative) - s_H(a_i, p_i))
        + norm_weight * mean_i (|raw a_i| - |raw p_i|)^2

(margin 1.2, alpha 2, norm weight 0.1 in HyNet's defaults); the second term asks the raw,
unnormalised outputs of a positive pair to have equal norms.

``shift_loss`` is this project's addition (off by default; ``train.py --shift_negatives``):
with a third patch per pair, cut a few pixels off the true projection (``datasets.
online_patches``), it asks s_H(a_i, p_i) to exceed s_H(a_i, shifted_i) by a small margin, so
that the descriptor tells a precise partner from a near-duplicate 2-5 px off.
"""
from __future__ import annotations

import torch


def hybrid_similarity(s: torch.Tensor, alpha: float) -> torch.Tensor:
    d = torch.sqrt((2.0 - 2.0 * s).clamp_min(1e-8))
    return (alpha * s - d) / (alpha + 2.0)


def hynet_loss(raw_a: torch.Tensor, raw_p: torch.Tensor, margin: float = 1.2, alpha: float = 2.0,
               norm_weight: float = 0.1) -> tuple[torch.Tensor, dict]:
    """raw_a, raw_p: (P,128) raw descriptors of P positive pairs (row i matches row i)."""
    a = raw_a / raw_a.norm(dim=1, keepdim=True).clamp_min(1e-8)
    p = raw_p / raw_p.norm(dim=1, keepdim=True).clamp_min(1e-8)
    sim = a @ p.t()                                          # (P,P); diagonal = positives
    eye = torch.eye(len(a), dtype=torch.bool, device=a.device)
    pos = sim.diagonal()
    blocked = torch.finfo(sim.dtype).min
    aa = (a @ a.t()).masked_fill(eye, blocked)               # negatives inside each side too
    pp = (p @ p.t()).masked_fill(eye, blocked)
    off = sim.masked_fill(eye, blocked)
    hardest = torch.stack([off.max(1).values, off.max(0).values,
                           aa.max(1).values, pp.max(1).values], 1).max(1).values
    triplet = (margin + hybrid_similarity(hardest, alpha) - hybrid_similarity(pos, alpha)).clamp_min(0)
    norm_term = (raw_a.norm(dim=1) - raw_p.norm(dim=1)).pow(2).mean()
    loss = triplet.mean() + norm_weight * norm_term
    return loss, {"triplet": float(triplet.mean()), "pos_sim": float(pos.mean()),
                  "neg_sim": float(hardest.mean())}


def _unit(raw: torch.Tensor) -> torch.Tensor:
    return raw / raw.norm(dim=1, keepdim=True).clamp_min(1e-8)


def shift_loss(raw_a: torch.Tensor, raw_p: torch.Tensor, raw_s: torch.Tensor, margin: float = 0.1,
               alpha: float = 2.0) -> tuple[torch.Tensor, dict]:
    """mean_i max(0, margin + s_H(a_i, s_i) - s_H(a_i, p_i)).

    raw_a, raw_p, raw_s: (P,128) raw descriptors of anchors, their partners and the partners'
    shifted patches (row i belongs together)."""
    a, p, sh = _unit(raw_a), _unit(raw_p), _unit(raw_s)
    pos, off = (a * p).sum(1), (a * sh).sum(1)
    term = (margin + hybrid_similarity(off, alpha) - hybrid_similarity(pos, alpha)).clamp_min(0)
    return term.mean(), {"shift": float(term.mean()), "shift_sim": float(off.mean()),
                         "shift_violations": float((off >= pos).float().mean())}

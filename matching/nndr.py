"""Nearest-neighbour distance-ratio matching (Lowe's ratio test), optionally mutual.

Descriptors: desc0 (N,D), desc1 (M,D) float. Returns matches0 (N,) int64 index into image 1 or
-1, and confidence (N,) float32 = 1 - ratio (0 for unmatched), so that stronger matches rank first.
"""
from __future__ import annotations

import numpy as np
import torch

DEFAULT_RATIO = 0.8
_BLOCK = 4096  # rows per block: bounds the (block, M) distance matrix at 10k keypoints


def _two_nearest(desc0: torch.Tensor, desc1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per row of desc0: distances (N,2) and indices (N,2) of its two nearest rows of desc1."""
    dists, idx = [], []
    k = min(2, len(desc1))
    sq1 = desc1.pow(2).sum(1)
    for start in range(0, len(desc0), _BLOCK):
        block = desc0[start:start + _BLOCK]
        d2 = block.pow(2).sum(1, keepdim=True) - 2 * block @ desc1.T + sq1[None]
        val, ind = torch.topk(d2, k, dim=1, largest=False)
        dists.append(val.clamp_min(0).sqrt())
        idx.append(ind)
    return torch.cat(dists), torch.cat(idx)


def nndr_match(desc0: np.ndarray, desc1: np.ndarray, ratio: float = DEFAULT_RATIO,
               mutual: bool = False) -> tuple[np.ndarray, np.ndarray]:
    for name, d in (("desc0", desc0), ("desc1", desc1)):
        if np.ndim(d) != 2:
            raise ValueError(f"{name} must be (N, D) descriptors, got shape {np.shape(d)}")
    if len(desc0) and len(desc1) and np.shape(desc0)[1] != np.shape(desc1)[1]:
        raise ValueError(f"descriptors of different widths: desc0 has {np.shape(desc0)[1]}, "
                         f"desc1 {np.shape(desc1)[1]} (SIFT's and CAR-HyNet's are both 128: "
                         f"were they made by the same method?)")
    n = len(desc0)
    matches = np.full(n, -1, np.int64)
    conf = np.zeros(n, np.float32)
    if n == 0 or len(desc1) < 2:
        # With fewer than two candidates the ratio is undefined: nothing passes the test.
        return matches, conf
    d0 = torch.from_numpy(np.ascontiguousarray(desc0, np.float32))
    d1 = torch.from_numpy(np.ascontiguousarray(desc1, np.float32))
    dist, idx = _two_nearest(d0, d1)
    r = dist[:, 0] / dist[:, 1].clamp_min(1e-12)
    # Two candidates with the same descriptor (a repeated pattern: tiles, screenshots) are a
    # tie, ratio 1; their distances are equal but not exactly 0 in the expanded form, so 0/0
    # scored some as perfect matches (confidence 1) to an arbitrary copy.
    r[(d1[idx[:, 0]] == d1[idx[:, 1]]).all(dim=1)] = 1.0
    ok = r < ratio
    if mutual:
        _, back = _two_nearest(d1, d0)
        ok &= back[idx[:, 0], 0] == torch.arange(n)
    ok_np = ok.numpy()
    matches[ok_np] = idx[:, 0].numpy()[ok_np]
    conf[ok_np] = (1.0 - r.numpy())[ok_np]
    return matches, conf

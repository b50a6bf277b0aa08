"""Positive patch pairs for CAR-HyNet training, cut from homography pairs.

A keypoint of image 0 and its ground-truth partner in image 1 form a positive pair; HyNet's loss
takes its negatives from the other pairs of the batch, so only positives are returned here.
Patches come from features/patches.py; this module only pairs them up.
"""
from __future__ import annotations

import numpy as np
import torch

Array = np.ndarray | torch.Tensor


def positive_pair_indices(gt0: Array, max_pairs: int | None = None,
                          rng: np.random.Generator | None = None) -> np.ndarray:
    """(P, 2) int64 (i, gt0[i]) for every matched keypoint, optionally a random subset.

    Args:
        gt0: (N,) ground-truth partner index in image 1, or -1.
        max_pairs: keep at most this many (a random subset drawn with rng, kept in index order).
    """
    gt0 = np.asarray(gt0.cpu() if isinstance(gt0, torch.Tensor) else gt0, dtype=np.int64)
    i = np.flatnonzero(gt0 >= 0)
    if max_pairs is not None and len(i) > max_pairs:
        if rng is None:
            raise ValueError("subsampling pairs needs a generator (rng)")
        i = np.sort(rng.choice(i, size=max_pairs, replace=False))
    return np.stack([i, gt0[i]], axis=1)


def positive_patch_pairs(patches0: Array, patches1: Array, gt0: Array,
                         max_pairs: int | None = None,
                         rng: np.random.Generator | None = None) -> Array:
    """Stack the patches of ground-truth matches.

    Args:
        patches0: (N, 3, 32, 32) patches of image-0 keypoints (numpy or torch).
        patches1: (M, 3, 32, 32) patches of image-1 keypoints (same type as patches0).
        gt0: (N,) ground-truth partner of each image-0 keypoint, -1 if none.
        max_pairs, rng: see positive_pair_indices.
    Returns:
        (P, 2, 3, 32, 32), same type, dtype and device as the inputs; [:, 0] from image 0.
    """
    if len(patches0) != len(gt0):
        raise ValueError(f"{len(patches0)} patches for image 0 but {len(gt0)} labels")
    idx = positive_pair_indices(gt0, max_pairs, rng)
    if isinstance(patches0, torch.Tensor):
        i = torch.as_tensor(idx, device=patches0.device)
        return torch.stack([patches0[i[:, 0]], patches1[i[:, 1]]], dim=1)
    return np.stack([patches0[idx[:, 0]], patches1[idx[:, 1]]], axis=1)

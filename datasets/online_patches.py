"""Fresh CAR-HyNet training batches, cut while training runs (one worker process).

Like the matcher's online pairs (``datasets.online_pairs``), every visit of a training image
draws a new homography and photometric change (``HomographyPairDataset``: the pair of image i in
epoch e depends only on (seed, e, i)). Per image the worker detects SIFT on both views, finds
the ground-truth correspondences, draws up to ``pairs_per_image`` of them and cuts only those
keypoints' 32x32 colour patches. ``images_per_batch`` images make one batch:

    (anchors (B,3,32,32) uint8, positives (B,3,32,32) uint8), row i of both is one true match

With ``shift_px = (low, high)`` a third tensor, shifted (B,3,32,32) uint8, is added: row i is
cut in image 1 with the positive's scale and orientation, but centred ``low``-``high`` px
(a random direction) away from the true projection of anchor i. It is the same scene point
seen slightly off, the near-duplicate that HyNet's in-batch negatives never contain; the
loss (``models.hynet_loss.shift_loss``) asks the positive to be closer to the anchor than it.

B <= images_per_batch * pairs_per_image (an image with fewer correspondences gives fewer).
HyNet's loss takes its negatives from the rest of the batch, so keeping many pairs from one
image gives the hard, same-scene negatives the validation's nearest-neighbour search meets.

With ``whole_pairs`` an item instead holds every keypoint of each pair, for the matching term
(``models.hynet_loss.matching_loss``), whose negatives are all the other keypoints of the
same image pair, the very candidates a nearest-neighbour or Sinkhorn matcher must reject:

    (patches0 (N,3,32,32) uint8, patches1 (M,3,32,32) uint8, gt0 (N,) int64, gt1 (M,) int64,
     counts (I,2) int64)

rows of the I images one after the other; ``counts[i]`` = (keypoints of image 0, of image 1)
of pair i; gt0 / gt1 index the partner within the same pair (-1: none).

Order: each (rank, epoch) walks its seeded shard of the image list (``shard_indices``) in
groups of ``images_per_batch``; ``start`` skips that many batches without computing them.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import torch

from datasets.online_pairs import shard_indices

# Batches come through ``datasets.online_pairs.online_loader`` (one spawned worker, exact order).


def shifted_keypoints(kp0, kp1, pairs: np.ndarray, H: np.ndarray, shift_px: tuple[float, float],
                      rng: np.random.Generator):
    """Keypoints of image 1 with the scale and orientation of each pair's partner, centred
    ``shift_px[0]``-``shift_px[1]`` px from the true projection of its image-0 keypoint.

    pairs: (P,2) rows (index in kp0, index in kp1). Returns features.sift.Keypoints (P)."""
    from datasets.homographies import warp_points
    projected = warp_points(H, kp0.xy[pairs[:, 0]].astype(np.float64))
    radius = rng.uniform(shift_px[0], shift_px[1], len(pairs))
    angle = rng.uniform(0.0, 2.0 * np.pi, len(pairs))
    offset = radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1)
    out = kp1.subset(pairs[:, 1])
    out.xy = (projected + offset).astype(np.float32)
    return out


def positive_patches(image0: np.ndarray, image1: np.ndarray, H: np.ndarray,
                     max_keypoints: int, count: int, rng: np.random.Generator,
                     sift=None, positive_px: float = 3.0,
                     shift_px: tuple[float, float] | None = None) -> tuple[np.ndarray, ...]:
    """Patches of up to ``count`` random true correspondences of one pair (image 0 -> 1).

    image0/1: (H,W,3) uint8 BGR of the same size; H: (3,3) image 0 -> image 1.
    positive_px: a keypoint pair is a true correspondence when the projection lies closer than
    this (image-1 pixels; mutual nearest neighbours). 3 is the evaluation's GT-correct radius;
    a smaller one trains on precise partners only.
    shift_px: (low, high) px; also cut each partner's patch off the true projection
    (``shifted_keypoints``).
    Returns (P,3,32,32) uint8 twice, row i of the second the partner of row i of the first;
    with shift_px a third, the shifted patches.
    """
    from datasets.ground_truth import gt_matches
    from datasets.patch_pairs import positive_pair_indices
    from features.sift import detect_sift
    size = (image0.shape[1], image0.shape[0])
    kp0 = detect_sift(image0, max_keypoints, sift)
    kp1 = detect_sift(image1, max_keypoints, sift)
    parts = 2 if shift_px is None else 3
    empty = tuple(np.zeros((0, 3, 32, 32), np.uint8) for _ in range(parts))
    if len(kp0) == 0 or len(kp1) == 0:
        return empty
    gt0, _ = gt_matches(kp0.xy, kp1.xy, H, size, size, thresh=positive_px)
    idx = positive_pair_indices(gt0, count, rng)
    if len(idx) == 0:
        return empty
    cuts = [(image0, kp0.subset(idx[:, 0])), (image1, kp1.subset(idx[:, 1]))]
    if shift_px is not None:
        cuts.append((image1, shifted_keypoints(kp0, kp1, idx, H, shift_px, rng)))
    return tuple(_cut(image, kp) for image, kp in cuts)


def pair_patches(image0: np.ndarray, image1: np.ndarray, H: np.ndarray, max_keypoints: int,
                 sift=None, positive_px: float = 3.0) -> tuple[np.ndarray, ...]:
    """Every keypoint's patch of one pair, with the ground truth.

    image0/1: (H,W,3) uint8 BGR of the same size; H: (3,3) image 0 -> image 1.
    Returns patches0 (N,3,32,32) uint8, patches1 (M,3,32,32) uint8, gt0 (N,) and gt1 (M,)
    int64 (mutual nearest neighbours closer than ``positive_px``; -1: no partner)."""
    from datasets.ground_truth import gt_matches
    from features.sift import detect_sift
    size = (image0.shape[1], image0.shape[0])
    kp0 = detect_sift(image0, max_keypoints, sift)
    kp1 = detect_sift(image1, max_keypoints, sift)
    if len(kp0) and len(kp1):
        gt0, gt1 = gt_matches(kp0.xy, kp1.xy, H, size, size, thresh=positive_px)
    else:
        gt0, gt1 = np.full(len(kp0), -1), np.full(len(kp1), -1)
    return _cut(image0, kp0), _cut(image1, kp1), gt0.astype(np.int64), gt1.astype(np.int64)


def _cut(image: np.ndarray, kp) -> np.ndarray:
    """(len(kp),3,32,32) uint8 patches of ``kp`` in ``image`` (none for no keypoints)."""
    from features.patches import extract_patches
    if len(kp) == 0:
        return np.zeros((0, 3, 32, 32), np.uint8)
    return np.round(extract_patches(image, kp) * 255).astype(np.uint8)


class OnlinePatchPairs(torch.utils.data.IterableDataset):
    """Iterate one rank's CAR-HyNet batches for one epoch, each made from fresh pairs."""

    def __init__(self, paths: Sequence[Path], *, size=(640, 480), max_keypoints: int = 1024,
                 photometric: bool = True, images_per_batch: int = 4, pairs_per_image: int = 64,
                 seed: int = 0, epoch: int = 0, rank: int = 0, world: int = 1, start: int = 0,
                 positive_px: float = 3.0, shift_px: tuple[float, float] | None = None,
                 whole_pairs: bool = False):
        super().__init__()
        self.whole_pairs = whole_pairs
        self.paths = [Path(p) for p in paths]
        self.size, self.max_keypoints, self.photometric = tuple(size), max_keypoints, photometric
        self.images_per_batch, self.pairs_per_image = images_per_batch, pairs_per_image
        self.seed, self.epoch, self.rank, self.world, self.start = seed, epoch, rank, world, start
        self.positive_px = positive_px
        self.shift_px = None if shift_px is None else tuple(shift_px)
        self._front_end = None

    def batches_per_epoch(self) -> int:
        return len(self.paths) // self.world // self.images_per_batch

    def __len__(self) -> int:
        return max(0, self.batches_per_epoch() - self.start)

    def _setup(self):
        """Heavy state, made in the process that iterates (the DataLoader worker)."""
        import cv2
        from datasets.homographies import TRAIN_PRESET
        from datasets.pairs import HomographyPairDataset
        from features.sift import create_sift
        cv2.setNumThreads(1)
        pairs = HomographyPairDataset(self.paths, TRAIN_PRESET, self.size,
                                      photometric=self.photometric, seed=self.seed)
        pairs.set_epoch(self.epoch)
        self._front_end = (pairs, create_sift())

    def image_positives(self, index: int) -> tuple[np.ndarray, ...]:
        """The positive patch pairs drawn from image ``index`` in this epoch."""
        if self._front_end is None:
            self._setup()
        pairs, sift = self._front_end
        item = pairs[index]
        # the trailing 7 gives the patch draws a stream of their own, apart from the pair's
        # homography and photometry (drawn from [seed, epoch, index])
        rng = np.random.default_rng([self.seed, self.epoch, index, 7])
        return positive_patches(item["image0"].numpy(), item["image1"].numpy(),
                                item["H_0to1"].numpy(), self.max_keypoints,
                                self.pairs_per_image, rng, sift, self.positive_px, self.shift_px)

    def image_pair(self, index: int) -> tuple[np.ndarray, ...]:
        """Every keypoint's patch of image ``index``'s pair in this epoch (``pair_patches``)."""
        if self._front_end is None:
            self._setup()
        pairs, sift = self._front_end
        item = pairs[index]
        return pair_patches(item["image0"].numpy(), item["image1"].numpy(),
                            item["H_0to1"].numpy(), self.max_keypoints, sift, self.positive_px)

    def __iter__(self) -> Iterator[tuple[torch.Tensor, ...]]:
        order = shard_indices(len(self.paths), self.epoch, self.seed, self.rank, self.world)
        per = self.images_per_batch
        draw = self.image_pair if self.whole_pairs else self.image_positives
        for number in range(self.start, self.batches_per_epoch()):
            drawn = [draw(int(i)) for i in order[number * per:(number + 1) * per]]
            batch = tuple(torch.from_numpy(np.concatenate(part)) for part in zip(*drawn))
            if self.whole_pairs:
                counts = np.array([(len(d[0]), len(d[1])) for d in drawn], np.int64)
                batch = batch + (torch.from_numpy(counts.reshape(-1, 2)),)
            yield batch

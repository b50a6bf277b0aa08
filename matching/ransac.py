"""Robust homography verification (cv2.findHomography), seeded so that results repeat.

The protocol's estimator is OpenCV's RANSAC ("ransac"). OpenCV's USAC framework offers better
ones, selectable as glue-factory's users select theirs: "lo-ransac" (USAC_DEFAULT: RANSAC with
local optimisation), "gc-ransac" (USAC_ACCURATE: graph-cut RANSAC) and "magsac" (USAC_MAGSAC:
MAGSAC++, which weighs each inlier by its residual instead of counting the 3 px band alike).
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import cv2
import numpy as np

RANSAC_THRESHOLD = 3.0
RANSAC_ITERATIONS = 3000
RANSAC_CONFIDENCE = 0.995
RANSAC_SEED = 0
MIN_HOMOGRAPHY_MATCHES = 4  # a homography needs four correspondences
# Inliers in a band this thin (its width over its length, inlier_spread) fix H along the band
# only: four points on a line are degenerate for a homography, and across a thin band its tilt
# is left to the noise. 200 matches scattered 2 px (std) about a 630 px line (ratio 0.01) gave
# 165 inliers and a mean corner error of 10 px on an 800x600 image.
THIN_INLIERS = 0.05
DEFAULT_ESTIMATOR = "ransac"
ESTIMATORS = {"ransac": cv2.RANSAC, "lo-ransac": cv2.USAC_DEFAULT,
              "gc-ransac": cv2.USAC_ACCURATE, "magsac": cv2.USAC_MAGSAC}

ESTIMATOR_LABELS = {"ransac": "RANSAC", "lo-ransac": "LO-RANSAC (OpenCV USAC_DEFAULT)",
                    "gc-ransac": "GC-RANSAC (OpenCV USAC_ACCURATE)",
                    "magsac": "MAGSAC++ (OpenCV USAC_MAGSAC)"}


def check_estimator(name: str) -> None:
    if name not in ESTIMATORS:
        raise ValueError(f"unknown estimator {name!r}; choose one of {', '.join(ESTIMATORS)}")


def check_ransac_settings(threshold: float, seed: int) -> None:
    """ValueError unless the threshold is a finite px count > 0 and the seed a whole number
    >= 0: OpenCV replaces a threshold <= 0 by 3 px without a word, and a NaN one finds no H,
    which would read as a pair without a homography."""
    if not (isinstance(threshold, numbers.Real) and not isinstance(threshold, bool)
            and math.isfinite(threshold) and threshold > 0):
        raise ValueError(f"ransac_threshold must be a finite number of px > 0, got {threshold!r}")
    if not (isinstance(seed, numbers.Integral) and not isinstance(seed, bool) and seed >= 0):
        raise ValueError(f"ransac_seed must be an integer >= 0, got {seed!r}")


@dataclass
class RansacResult:
    """H (3,3) float64 image0 -> image1, or None; inliers (K,) bool over the K input matches."""

    H: np.ndarray | None
    inliers: np.ndarray

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def ransac_homography(pts0: np.ndarray, pts1: np.ndarray, threshold: float = RANSAC_THRESHOLD,
                      iterations: int = RANSAC_ITERATIONS, seed: int = RANSAC_SEED,
                      estimator: str = DEFAULT_ESTIMATOR) -> RansacResult:
    """pts0, pts1: (K,2) matched pixel coordinates; ``estimator`` one of ESTIMATORS.

    ``seed``: findHomography draws its samples from a generator of its own with a fixed state
    (cv2.setRNGSeed does not reach it: measured on OpenCV 4.11, every seed gives the same fit),
    so its draws depend only on the order of the matches. Seed 0 (the protocol's) keeps the
    given order; another seed fits the matches in an order shuffled with that seed, which is
    how much of a result is RANSAC's luck shows (``evaluate.py --ransac_seed``).
    """
    check_estimator(estimator)
    check_ransac_settings(threshold, seed)
    k = len(pts0)
    if k < MIN_HOMOGRAPHY_MATCHES:
        return RansacResult(None, np.zeros(k, bool))
    order = np.arange(k) if seed == RANSAC_SEED else np.random.default_rng(seed).permutation(k)
    cv2.setRNGSeed(RANSAC_SEED)     # for any OpenCV path that does draw from cv::theRNG()
    H, mask = cv2.findHomography(np.asarray(pts0, np.float64)[order],
                                 np.asarray(pts1, np.float64)[order], ESTIMATORS[estimator],
                                 ransacReprojThreshold=threshold, maxIters=iterations,
                                 confidence=RANSAC_CONFIDENCE)
    if H is None or mask is None:
        return RansacResult(None, np.zeros(k, bool))
    inliers = np.zeros(k, bool)
    inliers[order] = mask.ravel().astype(bool)
    return RansacResult(H, inliers)


def inlier_spread(pts0: np.ndarray, pts1: np.ndarray) -> float:
    """How far the matched points stray from one line, in the image where they stray least:
    the smaller over the larger singular value of the centred (K,2) points (0 on a line, 1 for
    a round cloud). NaN under MIN_HOMOGRAPHY_MATCHES points; 0 when they share one location."""
    ratios = []
    for pts in (pts0, pts1):
        p = np.asarray(pts, np.float64).reshape(-1, 2)
        if len(p) < MIN_HOMOGRAPHY_MATCHES:
            return math.nan
        s = np.linalg.svd(p - p.mean(0), compute_uv=False)
        ratios.append(s[1] / s[0] if s[0] > 0 else 0.0)
    return min(ratios)


def refine_homography(pts0: np.ndarray, pts1: np.ndarray, H: np.ndarray, inliers: np.ndarray,
                      radius: float, rounds: int = 2) -> np.ndarray:
    """Local optimisation after RANSAC: refit H by least squares, ``rounds`` times, on the
    inliers within ``radius`` px of the current estimate (image-1 pixels).

    OpenCV's final fit weighs every inlier of the 3 px model alike, and the few that lie 1-3 px
    off pull the corners by several pixels (weights/README.md, "Where the AUC goes"). A round
    that would keep fewer than 8 inliers, or whose fit fails, keeps the H it had.
    pts0, pts1: (K,2) matched pixel coordinates; H: (3,3) RANSAC's estimate; inliers: (K,) bool.
    Returns the refined (3,3) H; the inlier set is left to the caller (RANSAC's).
    """
    p0 = np.asarray(pts0, np.float64).reshape(-1, 2)
    p1 = np.asarray(pts1, np.float64).reshape(-1, 2)
    inliers = np.asarray(inliers, bool)
    for _ in range(rounds):
        proj = cv2.perspectiveTransform(p0.reshape(-1, 1, 2), H).reshape(-1, 2)
        keep = inliers & (np.linalg.norm(proj - p1, axis=1) < radius)
        if keep.sum() < 8:
            break
        refit, _ = cv2.findHomography(p0[keep], p1[keep], 0)
        if refit is None or not np.isfinite(refit).all():
            break
        H = refit
    return H

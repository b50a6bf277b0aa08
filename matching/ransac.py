"""RANSAC homography verification (cv2.findHomography), seeded so that results repeat."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

RANSAC_THRESHOLD = 3.0
RANSAC_ITERATIONS = 3000
RANSAC_CONFIDENCE = 0.995
RANSAC_SEED = 0
MIN_MATCHES = 4  # a homography needs four correspondences


@dataclass
class RansacResult:
    """H (3,3) float64 image0 -> image1, or None; inliers (K,) bool over the K input matches."""

    H: np.ndarray | None
    inliers: np.ndarray

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def ransac_homography(pts0: np.ndarray, pts1: np.ndarray, threshold: float = RANSAC_THRESHOLD,
                      iterations: int = RANSAC_ITERATIONS, seed: int = RANSAC_SEED) -> RansacResult:
    """pts0, pts1: (K,2) matched pixel coordinates."""
    k = len(pts0)
    if k < MIN_MATCHES:
        return RansacResult(None, np.zeros(k, bool))
    # OpenCV's RANSAC draws from cv::theRNG(); seeding it makes every run identical.
    cv2.setRNGSeed(seed)
    H, mask = cv2.findHomography(pts0.astype(np.float64), pts1.astype(np.float64), cv2.RANSAC,
                                 ransacReprojThreshold=threshold, maxIters=iterations,
                                 confidence=RANSAC_CONFIDENCE)
    if H is None or mask is None:
        return RansacResult(None, np.zeros(k, bool))
    return RansacResult(H, mask.ravel().astype(bool))

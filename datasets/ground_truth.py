"""Ground-truth correspondences between two keypoint sets related by a known homography.

`gt_matches` labels keypoint i of image 0 and keypoint j of image 1 as a match when they are
mutual nearest neighbours, with distance < thresh, after projecting image-0 keypoints into
image 1 by H (the reference's rule, §4.3; distances are measured in image-1 pixels only).
Everything else is unmatched (UNMATCHED = -1).

Visibility (not in the reference): keypoints of image 0 whose projection falls outside image 1,
and keypoints of image 1 whose back-projection by H⁻¹ falls outside image 0, take no part and
stay unmatched. An image covers [-0.5, W - 0.5] × [-0.5, H - 0.5] (pixel centres at integers).

The search uses KD-trees (`scipy.spatial.cKDTree`) with a distance bound, so memory stays O(N + M)
at 10k keypoints instead of the reference's dense N × M matrix.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .homographies import warp_points

UNMATCHED = -1


def inside_image(pts: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(N,) bool: finite points (N, 2) inside an image of size (W, H)."""
    w, h = size
    x, y = pts[:, 0], pts[:, 1]
    return np.isfinite(pts).all(axis=1) & (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)


def _nearest(tree_pts: np.ndarray, query: np.ndarray, thresh: float) -> np.ndarray:
    """Index into tree_pts of each query's nearest neighbour closer than thresh, else -1."""
    out = np.full(len(query), UNMATCHED, dtype=np.int64)
    if len(tree_pts) == 0 or len(query) == 0:
        return out
    dist, idx = cKDTree(tree_pts).query(query, k=1, distance_upper_bound=thresh)
    ok = dist < thresh
    out[ok] = idx[ok]
    return out


def _mutual_pass(proj0: np.ndarray, kpts1: np.ndarray, cand0: np.ndarray, cand1: np.ndarray,
                 thresh: float) -> tuple[np.ndarray, np.ndarray]:
    """Mutual nearest neighbours between candidate subsets; returns matched (i, j) index arrays."""
    nn01 = _nearest(kpts1[cand1], proj0[cand0], thresh)   # positions into cand1
    nn10 = _nearest(proj0[cand0], kpts1[cand1], thresh)   # positions into cand0
    a = np.flatnonzero(nn01 >= 0)
    mutual = nn10[nn01[a]] == a
    a = a[mutual]
    return cand0[a], cand1[nn01[a]]


def gt_matches(kpts0: np.ndarray, kpts1: np.ndarray, H: np.ndarray, size1: tuple[int, int],
               size0: tuple[int, int], thresh: float = 3.0,
               n_iters: int = 1, check_visibility: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth matches under a homography.

    Args:
        kpts0: (N, 2) keypoints (x, y) of image 0.
        kpts1: (M, 2) keypoints of image 1.
        H: (3, 3) homography image 0 → image 1.
        size1, size0: (W, H) of image 1 and image 0.
        thresh: max distance in image-1 pixels (strict).
        n_iters: mutual-NN passes; each later pass runs on the keypoints still unmatched (the
            reference uses 1 in training and 3 in evaluation).
        check_visibility: drop keypoints that fall outside the other image (forward by H,
            backward by H⁻¹); False gives the reference's behaviour (no visibility test).
    Returns:
        gt0: (N,) int64, index into kpts1 or -1; gt1: (M,) int64, index into kpts0 or -1.
    """
    kpts0 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
    gt0 = np.full(len(kpts0), UNMATCHED, dtype=np.int64)
    gt1 = np.full(len(kpts1), UNMATCHED, dtype=np.int64)
    proj0 = warp_points(H, kpts0)
    if check_visibility:
        visible0 = inside_image(proj0, size1)
        visible1 = inside_image(warp_points(np.linalg.inv(H), kpts1), size0)
    else:
        visible0 = np.isfinite(proj0).all(axis=1)
        visible1 = np.ones(len(kpts1), dtype=bool)
    for _ in range(n_iters):
        cand0 = np.flatnonzero(visible0 & (gt0 < 0))
        cand1 = np.flatnonzero(visible1 & (gt1 < 0))
        i, j = _mutual_pass(proj0, kpts1, cand0, cand1, thresh)
        if len(i) == 0:
            break
        gt0[i], gt1[j] = j, i
    return gt0, gt1


def reprojection_error(kpts0: np.ndarray, kpts1: np.ndarray, H: np.ndarray) -> np.ndarray:
    """(K,) distance in image 1 between H·kpts0[k] and kpts1[k] for paired rows (K, 2)."""
    return np.linalg.norm(warp_points(H, kpts0) - np.asarray(kpts1, dtype=np.float64), axis=1)


def correct_matches(kpts0: np.ndarray, kpts1: np.ndarray, matches0: np.ndarray, H: np.ndarray,
                    thresh: float = 3.0) -> np.ndarray:
    """Which predicted matches agree with the true homography (reprojection error < thresh).

    Args:
        kpts0: (N, 2), kpts1: (M, 2) keypoints.
        matches0: (N,) int, index into kpts1 or -1 (unmatched); or (K, 2) int index pairs.
        H: (3, 3) true homography image 0 → image 1.
    Returns:
        (N,) bool for the (N,) form (False where unmatched), or (K,) bool for the pairs form.
    """
    matches0 = np.asarray(matches0, dtype=np.int64)
    kpts0 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
    if matches0.ndim == 2:
        return reprojection_error(kpts0[matches0[:, 0]], kpts1[matches0[:, 1]], H) < thresh
    ok = np.zeros(len(matches0), dtype=bool)
    i = np.flatnonzero(matches0 >= 0)
    ok[i] = reprojection_error(kpts0[i], kpts1[matches0[i]], H) < thresh
    return ok


def correct_ends(kpts0: np.ndarray, ends1: np.ndarray, H: np.ndarray,
                 thresh: float = 3.0) -> np.ndarray:
    """Which matches agree with the true homography, judged at their image-1 ends.

    Args:
        kpts0: (N, 2) keypoints of image 0; ends1: (N, 2) the image-1 end of each one's match
            (NaN where unmatched; e.g. sub-pixel refined points, matching.pipeline.match_endpoints).
        H: (3, 3) true homography image 0 → image 1.
    Returns:
        (N,) bool, False where unmatched.
    """
    ends1 = np.asarray(ends1, dtype=np.float64).reshape(-1, 2)
    ok = np.zeros(len(ends1), dtype=bool)
    i = np.flatnonzero(np.isfinite(ends1).all(axis=1))
    ok[i] = reprojection_error(np.asarray(kpts0, np.float64).reshape(-1, 2)[i], ends1[i], H) < thresh
    return ok

"""Sub-pixel refinement of matched points, between two RANSAC runs.

Why: SIFT places a keypoint to a fraction of its scale, so a true match between two detections
is often 1-3 px off. RANSAC keeps such matches (its threshold is 3 px) and OpenCV's final
least-squares fit weighs them like the precise ones; the few of them pull the corners by
pixels, and that is most of the AUC@5 every method loses (weights/README.md, "Where the AUC
goes"). Moving each match's image-1 point to where image 0's patch really lies removes the
error at its source, whatever matcher made the match.

How, for a match (p0, p1) and RANSAC's homography H (image 0 -> image 1):
  1. the template: image 0 around p0, resampled on a (2R+1)^2 pixel grid of image 1's frame
     through the local affine map of H at p0 (so rotation, scale and shear are undone; only
     H's derivative is used, not its translation, which is what the refinement corrects);
  2. a coarse search: normalised cross-correlation of the template with image 1 at whole-pixel
     offsets within +-S of p1;
  3. Lucas-Kanade: Gauss-Newton on a translation from the best offset, on intensities
     normalised per patch (gain and offset changes between the views cost nothing).
A match moves only when its peak correlation reaches ``min_ncc``, the peak lies inside the
search window (not on its rim) and Lucas-Kanade settles within a pixel of it; every other
match keeps its point. Points are never moved in image 0. The pipeline then runs RANSAC again
on the moved matches only (matching/pipeline.py): one that found no fit is wrong, or lies
where the images hold nothing precise.

Shapes: pts0, pts1 (K,2) float pixel coordinates (x, y) of K matches; images (H,W) float32.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from features.sift import to_gray

REFINE_RADIUS = 7           # template half-size in px: a 15x15 patch (chosen on validation)
REFINE_SEARCH = 5           # whole-pixel search within +-5 px: past RANSAC's 3 px (chosen on validation)
REFINE_MIN_NCC = 0.5        # weaker peaks (flat or repeated texture) leave the point alone
REFINE_ITERATIONS = 5       # Gauss-Newton steps
REFINE_MIN_VOTES = 8        # fewer refined matches than this: every match votes in RANSAC again
_REMAP_ROWS = 30_000        # cv2.remap maps must stay below 32,767 rows


@dataclass(frozen=True)
class Refinement:
    """points1 (K,2) float64: the refined image-1 point of each match (the input where not
    moved); moved (K,) bool; ncc (K,) float64: the coarse search's peak correlation (-1 where
    the patch left the image)."""

    points1: np.ndarray
    moved: np.ndarray
    ncc: np.ndarray


def gray_intensities(image: np.ndarray) -> np.ndarray:
    """(H,W,3) BGR or (H,W) uint8 -> (H,W) float32 grey, as SIFT sees the image."""
    return to_gray(image).astype(np.float32)


def voting_matches(moved: np.ndarray) -> np.ndarray:
    """(K,) bool: the matches that vote in the RANSAC after refinement, the moved ones, or
    every match when fewer than REFINE_MIN_VOTES moved (too few to fit on alone)."""
    moved = np.asarray(moved, bool)
    return moved if moved.sum() >= REFINE_MIN_VOTES else np.ones(len(moved), bool)


def homography_jacobian(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(K,2,2): d(H x)/dx at each of the (K,2) points."""
    x, y = pts[:, 0], pts[:, 1]
    w = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    u = H[0, 0] * x + H[0, 1] * y + H[0, 2]
    v = H[1, 0] * x + H[1, 1] * y + H[1, 2]
    J = np.empty((len(pts), 2, 2))
    for r, num in ((0, u), (1, v)):
        for c in (0, 1):
            J[:, r, c] = (H[r, c] * w - num * H[2, c]) / w ** 2
    return J


def sample(image: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples of an (H,W) float32 image at pts (..., 2) -> (...); NaN outside."""
    shape = pts.shape[:-1]
    flat = pts.reshape(-1, 2).astype(np.float32)
    h, w = image.shape
    inside = ((flat[:, 0] >= 0) & (flat[:, 0] <= w - 1) & (flat[:, 1] >= 0)
              & (flat[:, 1] <= h - 1))
    out = np.empty(len(flat), np.float32)
    for s in range(0, len(flat), _REMAP_ROWS):
        chunk = flat[s:s + _REMAP_ROWS]
        out[s:s + len(chunk)] = cv2.remap(image, chunk[:, :1].copy(), chunk[:, 1:].copy(),
                                          cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[:, 0]
    out[~inside] = np.nan
    return out.reshape(shape)


def _grid(radius: int) -> np.ndarray:
    """(T,2) whole-pixel offsets of a (2r+1)^2 patch, T = (2r+1)^2."""
    r = np.arange(-radius, radius + 1, dtype=np.float64)
    gx, gy = np.meshgrid(r, r)
    return np.stack([gx.ravel(), gy.ravel()], 1)


def _normalise(patches: np.ndarray) -> np.ndarray:
    """Zero mean, unit norm along the last axis (NaN stays NaN)."""
    centred = patches - patches.mean(-1, keepdims=True)
    return centred / (np.sqrt((centred ** 2).sum(-1, keepdims=True)) + 1e-6)


def _coarse_search(template: np.ndarray, image1: np.ndarray, pts1: np.ndarray,
                   grid: np.ndarray, search: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """NCC at whole-pixel offsets: (K,2) best offset, (K,) its correlation, (K,) bool: the
    peak is inside the window, not on its rim."""
    offsets = _grid(search)                                               # (D,2)
    windows = sample(image1, pts1[:, None, None] + offsets[None, :, None] + grid[None, None])
    ncc = (_normalise(windows) * _normalise(template)[:, None]).sum(-1)   # (K,D)
    ncc = np.nan_to_num(ncc, nan=-1.0)
    best = ncc.argmax(1)
    side = 2 * search + 1
    col, row = best % side, best // side
    interior = (col > 0) & (col < side - 1) & (row > 0) & (row < side - 1)
    return offsets[best], ncc[np.arange(len(best)), best], interior


def _lucas_kanade(template: np.ndarray, image1: np.ndarray, grads: tuple, start: np.ndarray,
                  grid: np.ndarray, iterations: int) -> np.ndarray:
    """(K,2) translation from ``start`` (K,2) that fits image 1 to the template, on intensities
    normalised per patch; a step is capped at 1 px."""
    t = template - template.mean(1, keepdims=True)
    t = t / (t.std(1, keepdims=True) + 1e-6)
    shift = np.zeros_like(start)
    for _ in range(iterations):
        pts = (start + shift)[:, None] + grid[None]
        w = sample(image1, pts)
        sd = w.std(1, keepdims=True) + 1e-6
        residual = t - (w - w.mean(1, keepdims=True)) / sd
        jx, jy = (sample(g, pts) / sd for g in grads)
        jx, jy = jx - jx.mean(1, keepdims=True), jy - jy.mean(1, keepdims=True)
        a, b, c = (jx * jx).sum(1), (jx * jy).sum(1), (jy * jy).sum(1)
        ex, ey = (jx * residual).sum(1), (jy * residual).sum(1)
        det = a * c - b * b
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.stack([(c * ex - b * ey) / det, (a * ey - b * ex) / det], 1)
        shift = shift + np.nan_to_num(step, nan=0.0, posinf=0.0, neginf=0.0).clip(-1.0, 1.0)
    return shift


def _grey_float(image: np.ndarray, name: str) -> np.ndarray:
    """``image`` as the (H,W) float32 the sampling needs; ValueError for a colour image."""
    image = np.asarray(image)
    if image.ndim != 2:
        raise ValueError(f"{name} must be an (H, W) grey image (gray_intensities gives one), "
                         f"got shape {image.shape}")
    return np.ascontiguousarray(image, np.float32)


def refine_matches(image0: np.ndarray, image1: np.ndarray, pts0: np.ndarray, pts1: np.ndarray,
                   H: np.ndarray, radius: int = REFINE_RADIUS, search: int = REFINE_SEARCH,
                   min_ncc: float = REFINE_MIN_NCC,
                   iterations: int = REFINE_ITERATIONS) -> Refinement:
    """Move each match's image-1 point to where image 0's patch around its image-0 point fits.

    image0, image1: (H,W) float32 grey (``gray_intensities``); pts0, pts1: (K,2) the matches in those
    images' pixels; H: (3,3) image 0 -> image 1 (RANSAC's estimate). Returns a Refinement.
    """
    image0, image1 = (_grey_float(im, name) for im, name in ((image0, "image0"),
                                                              (image1, "image1")))
    p0 = np.asarray(pts0, np.float64).reshape(-1, 2)
    p1 = np.asarray(pts1, np.float64).reshape(-1, 2)
    if len(p0) != len(p1):
        raise ValueError(f"pts0 holds {len(p0)} points and pts1 {len(p1)}: one per match each")
    if H is None or np.shape(H) != (3, 3):
        raise ValueError(f"H must be a 3x3 homography (image 0 -> image 1), got "
                         f"{'None' if H is None else np.shape(H)}")
    k = len(p0)
    if k == 0:
        return Refinement(p1.copy(), np.zeros(0, bool), np.zeros(0))
    grid = _grid(radius)                                                   # (T,2)
    with np.errstate(divide="ignore", invalid="ignore"):
        back = np.linalg.inv(homography_jacobian(np.asarray(H, np.float64), p0))  # (K,2,2)
    usable = np.isfinite(back).all(axis=(1, 2))
    back[~usable] = 0.0
    template = sample(image0, p0[:, None] + np.einsum("kij,tj->kti", back, grid))  # (K,T)
    offset, ncc, interior = _coarse_search(template, image1, p1, grid, search)
    grads = (cv2.Sobel(image1, cv2.CV_32F, 1, 0, ksize=3) / 8.0,
             cv2.Sobel(image1, cv2.CV_32F, 0, 1, ksize=3) / 8.0)
    start = p1 + offset
    shift = _lucas_kanade(template, image1, grads, start, grid, iterations)
    moved = usable & (ncc >= min_ncc) & interior & (np.abs(shift).max(1) < 1.0)
    moved &= np.isfinite(template).all(1)
    out = p1.copy()
    out[moved] = (start + shift)[moved]
    return Refinement(out, moved, ncc)

"""Random homographies for synthetic image pairs, and the small helpers around them.

Coordinates are (x, y) pixels with the origin at the centre of the top-left pixel (the OpenCV
convention used by `cv2.warpPerspective`, `cv2.resize` and SIFT). A homography `H` maps image-0
pixels to image-1 pixels: `image1 = cv2.warpPerspective(image0, H, (W, H))`.

The sampler follows the reference's `get_perspective_mat` (reference-implementation.md §4.2):

    H = T · (R_s · Shear · P)

* P      perspective: row 3 = (p_x, p_y, 1), p ~ Normal(0, perspective / 2), about the origin.
* Shear  R(-a) · diag(s_x, s_y, 1) · R(a), a ~ U(-shear_angle, shear_angle); the rotations turn
         about the image centre, the diagonal scales about the origin (as the reference does).
         With prob 1/2: s ~ U(1, 1 + shear), s_x = 1, s_y = 1/s; else s ~ U(1 - shear, 1), s_x = s.
* R_s    rotation θ ~ U(-rotation, rotation) with isotropic zoom s ~ U(1, 1 + 2·scale), about the
         centre (zoom-in only, as in the reference).
* T      translation by (±v_x, ±v_y), v = int(U(0, translation) · size). The sign is chosen per
         axis: with prob 1/2 by the left/top rule (move right/down if the warped patch crosses the
         left/top border, else left/up), else by the right/bottom rule (move right/down if the
         warped patch stays inside the right/bottom border, else left/up). The patch is the
         top-left-anchored rectangle [0, int(patch_ratio·W)] × [0, int(patch_ratio·H)].

Deviation (reference bug §8.13): the translation can push the view out of frame. With
`overlap_guard=True` (default) the sampler redraws, from the same generator, until warped image 0
covers at least `min_coverage` of image 1 and the warp does not fold image 0 (positive projective
depth at its corners). `dataclasses.replace(preset, overlap_guard=False)` restores the reference.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HomographyPreset:
    """Ranges of the random homography (reference-implementation.md §4.2)."""

    patch_ratio: float = 0.85      # patch whose warped corners drive the translation signs
    perspective: float = 0.0       # p_x, p_y ~ Normal(0, perspective / 2)
    shear: float = 0.04            # anisotropic ratio range around 1
    shear_angle_deg: float = 10.0  # direction of the shear axes, ± this
    rotation_deg: float = 25.0     # in-plane rotation, ± this
    scale: float = 0.6             # isotropic zoom ~ U(1, 1 + 2·scale)
    translation: float = 0.6       # |t| ≤ translation · image size per axis
    overlap_guard: bool = True     # redraw views that leave the frame (deviation, see module doc)
    min_coverage: float = 0.3      # fraction of image 1 that warped image 0 must cover
    max_attempts: int = 50         # redraws before the best attempt seen is returned


TRAIN_PRESET = HomographyPreset(perspective=0.0)
TEST_PRESET = HomographyPreset(perspective=0.0008)

# Sample grid used to measure coverage: cell centres of a GRID_X × GRID_Y lattice over image 1.
GRID_X, GRID_Y = 32, 24


def warp_points(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a homography to points.

    Args:
        H: (3, 3) homography.
        pts: (N, 2) points (x, y).
    Returns:
        (N, 2) float64 warped points. Points on the line at infinity give inf/nan.
    """
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    homog = pts @ np.asarray(H, dtype=np.float64)[:, :2].T + np.asarray(H, dtype=np.float64)[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return homog[:, :2] / homog[:, 2:3]


def resize_scale(src_size: tuple[int, int], dst_size: tuple[int, int]) -> tuple[float, float]:
    """(s_x, s_y) factors of a resize from src_size (W, H) to dst_size (W, H)."""
    return dst_size[0] / src_size[0], dst_size[1] / src_size[1]


def scaling_matrix(scale: tuple[float, float], half_pixel: bool = True) -> np.ndarray:
    """(3, 3) map from original to resized pixel coordinates.

    `cv2.resize` aligns pixel *edges*, so a pixel centre x goes to (x + 0.5)·s − 0.5. With
    `half_pixel=False` it is the plain diag(s_x, s_y, 1) the reference uses (off by up to
    |s − 1|/2 px; listed in docs/DEVIATIONS.md).
    """
    sx, sy = scale
    S = np.diag([sx, sy, 1.0])
    if half_pixel:
        S[0, 2], S[1, 2] = 0.5 * (sx - 1.0), 0.5 * (sy - 1.0)
    return S


def scale_homography(H: np.ndarray, scale0: tuple[float, float], scale1: tuple[float, float],
                     half_pixel: bool = True) -> np.ndarray:
    """Re-express H (image 0 → image 1) after resizing image 0 by scale0 and image 1 by scale1.

    Returns S1 · H · S0⁻¹, (3, 3) float64, normalised so that H[2, 2] = 1.
    """
    S0 = scaling_matrix(scale0, half_pixel)
    S1 = scaling_matrix(scale1, half_pixel)
    return normalise_homography(S1 @ np.asarray(H, dtype=np.float64) @ np.linalg.inv(S0))


def normalise_homography(H: np.ndarray) -> np.ndarray:
    """Divide by H[2, 2] (the usual scale-free form); (3, 3) float64."""
    H = np.asarray(H, dtype=np.float64)
    return H / H[2, 2]


# A homography of image pixels whose condition number is above this is taken as singular
# (a translation of a few thousand pixels with perspective terms is about 1e7).
MAX_CONDITION = 1e12


def check_true_homography(H: np.ndarray, where: str) -> np.ndarray:
    """``H`` (3, 3) float64 when it can serve as a test pair's ground truth; else a DatasetError
    naming ``where``. A NaN, infinite or singular H would score as a failure of every method,
    not as an error, and one with H[2, 2] = 0 cannot be normalised."""
    from datasets.errors import DatasetError
    H = np.asarray(H, dtype=np.float64)
    if not np.isfinite(H).all() or not np.linalg.cond(H) < MAX_CONDITION:
        raise DatasetError(f"{where}: the homography is not finite and invertible")
    if H[2, 2] == 0:
        raise DatasetError(f"{where}: the homography's H[2, 2] is 0 (it sends the origin to "
                           f"infinity), so it cannot be normalised")
    return H


def about_centre(A: np.ndarray, cx: float, cy: float) -> np.ndarray:
    """3×3 form of the linear map A (2×2) that keeps the point (cx, cy) fixed."""
    M = np.eye(3)
    M[:2, :2] = A
    M[:2, 2] = np.array([cx, cy]) - A @ np.array([cx, cy])
    return M


def rotation_2x2(theta: float) -> np.ndarray:
    """(2, 2) the rotation by theta radians, from x towards y."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def _perspective(preset: HomographyPreset, rng: np.random.Generator) -> np.ndarray:
    P = np.eye(3)
    P[2, :2] = rng.normal(0.0, preset.perspective / 2, size=2) if preset.perspective > 0 else 0.0
    return P


def _shear(preset: HomographyPreset, cx: float, cy: float, rng: np.random.Generator) -> np.ndarray:
    if rng.random() > 0.5:
        sx, sy = 1.0, 1.0 / rng.uniform(1.0, 1.0 + preset.shear)
    else:
        sx, sy = rng.uniform(1.0 - preset.shear, 1.0), 1.0
    a = np.deg2rad(rng.uniform(-preset.shear_angle_deg, preset.shear_angle_deg))
    return (about_centre(rotation_2x2(-a), cx, cy) @ np.diag([sx, sy, 1.0])
            @ about_centre(rotation_2x2(a), cx, cy))


def _scaled_rotation(preset: HomographyPreset, cx: float, cy: float,
                     rng: np.random.Generator) -> np.ndarray:
    theta = np.deg2rad(rng.uniform(-preset.rotation_deg, preset.rotation_deg))
    zoom = rng.uniform(1.0, 1.0 + 2.0 * preset.scale)
    return about_centre(zoom * rotation_2x2(theta), cx, cy)


def _translation(preset: HomographyPreset, width: int, height: int, corners: np.ndarray,
                 rng: np.random.Generator) -> np.ndarray:
    """Translation whose signs depend on where the warped patch corners (4, 2) lie."""
    size = np.array([width, height], dtype=np.float64)
    t = np.zeros(2)
    for axis in range(2):
        value = int(rng.uniform(0.0, preset.translation) * size[axis])
        if rng.random() > 0.5:  # left/top rule: pull back in if the patch crosses that border
            t[axis] = value if corners[:, axis].min() < 0 else -value
        else:                   # right/bottom rule: push towards that border if not crossing it
            t[axis] = value if (size[axis] - corners[:, axis]).min() > 0 else -value
    T = np.eye(3)
    T[:2, 2] = t
    return T


def _draw_once(width: int, height: int, preset: HomographyPreset,
               rng: np.random.Generator) -> np.ndarray:
    """One draw of the reference sampler, no overlap check."""
    cx, cy = width // 2, height // 2   # the reference's centre (integer division)
    full_w, full_h = 2 * cx, 2 * cy    # the reference derives the size back from the centre
    patch = np.array([[0, 0], [0, int(preset.patch_ratio * full_h)],
                      [int(preset.patch_ratio * full_w), int(preset.patch_ratio * full_h)],
                      [int(preset.patch_ratio * full_w), 0]], dtype=np.float64)
    P = _perspective(preset, rng)
    shear = _shear(preset, cx, cy, rng)
    H = _scaled_rotation(preset, cx, cy, rng) @ shear @ P
    T = _translation(preset, full_w, full_h, warp_points(H, patch), rng)
    return normalise_homography(T @ H)


def image_corners(width: float, height: float) -> np.ndarray:
    """(4, 2) corners (0,0), (W,0), (W,H), (0,H), the corner-error convention."""
    return np.array([[0, 0], [width, 0], [width, height], [0, height]], dtype=np.float64)


def folds_image(H: np.ndarray, width: int, height: int) -> bool:
    """True if some point of image 0 reaches the line at infinity (projective depth ≤ 0).

    The depth is affine in (x, y), so checking the four corners covers the whole image.
    """
    depth = image_corners(width, height) @ H[2, :2] + H[2, 2]
    return bool(np.any(depth <= 0))


def coverage(H: np.ndarray, width: int, height: int) -> float:
    """Fraction of image 1 (same size as image 0) whose pre-image under H lies inside image 0."""
    xs = (np.arange(GRID_X) + 0.5) * width / GRID_X - 0.5
    ys = (np.arange(GRID_Y) + 0.5) * height / GRID_Y - 0.5
    grid = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    back = warp_points(np.linalg.inv(H), grid)
    inside = ((back[:, 0] >= -0.5) & (back[:, 0] <= width - 0.5)
              & (back[:, 1] >= -0.5) & (back[:, 1] <= height - 0.5))
    return float(inside.mean())


def sample_homography(width: int, height: int, preset: HomographyPreset,
                      rng: np.random.Generator) -> np.ndarray:
    """Draw a random homography for an image of size (width, height).

    Args:
        width, height: size of image 0 (the warp keeps the size).
        preset: ranges, e.g. TRAIN_PRESET or TEST_PRESET.
        rng: the only source of randomness; the same generator state gives the same H.
    Returns:
        (3, 3) float64 homography image 0 → image 1, H[2, 2] = 1.
    """
    if not preset.overlap_guard:
        return _draw_once(width, height, preset, rng)
    best, best_cov = None, -1.0
    for _ in range(max(1, preset.max_attempts)):
        H = _draw_once(width, height, preset, rng)
        cov = -1.0 if folds_image(H, width, height) else coverage(H, width, height)
        if cov >= preset.min_coverage:
            return H
        if best is None or cov > best_cov:
            best, best_cov = H, cov
    return best

"""Rotation- and scale-normalised colour patches for CAR-HyNet.

Recipe (reference-implementation.md §1.5), per keypoint:
  * sample a 64x64 patch from the pyramid image of the keypoint's (octave, layer);
  * one patch pixel = one keypoint sigma (kp.size/2 original px = kp.size*scale/2 octave px);
  * rotated by phi = 360 - kp.angle (OpenCV's SIFT-descriptor convention), keypoint at (31.5, 31.5);
  * bicubic (INTER_CUBIC), zero outside the image;
  * 2x2 area average to 32x32 (what INTER_AREA does for an exact 2x reduction), /255, clipped to [0,1].

Vectorised: the keypoints of one pyramid level are sampled by cv2.remap calls over a tiled
coordinate map (one call per 8,176 patches), so there is no Python loop per keypoint. They are
sampled in Morton (Z-curve) order of their positions: neighbouring tiles then read overlapping
source windows, which stay in cache (the octave -1 image alone is 3200x2400x3 floats).

Output: (N, 3, 32, 32) float32, BGR channel order (as the reference feeds CAR-HyNet).
"""
from __future__ import annotations

import cv2
import numpy as np

from features.pyramid import FIRST_OCTAVE, GaussianPyramid, build_pyramid
from features.sift import Keypoints, unpack_octave

RAW_SIZE = 64
PATCH_SIZE = 32


def patch_affines(kpts: Keypoints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per keypoint: octave, layer and the 2x3 affine mapping octave-image px -> 64-patch px.

    Returns octave (N,), layer (N,), affine (N,2,3) float64.
    """
    octave, layer = unpack_octave(kpts.octave)
    scale = np.power(2.0, -octave.astype(np.float64))
    step = kpts.size.astype(np.float64) * scale / 2.0          # sigma in octave-image px
    step = np.maximum(step, 1e-6)                               # guards degenerate sizes
    phi = 360.0 - kpts.angle.astype(np.float64)
    phi = np.where(np.abs(phi - 360.0) < np.finfo(np.float32).eps, 0.0, phi)
    rad = np.deg2rad(phi)
    cos, sin = np.cos(rad) / step, np.sin(rad) / step
    centre = kpts.xy.astype(np.float64) * scale[:, None]
    half = (RAW_SIZE - 1) / 2.0
    affine = np.empty((len(kpts), 2, 3), np.float64)
    affine[:, 0, 0], affine[:, 0, 1] = cos, -sin
    affine[:, 1, 0], affine[:, 1, 1] = sin, cos
    affine[:, 0, 2] = half - (cos * centre[:, 0] - sin * centre[:, 1])
    affine[:, 1, 2] = half - (sin * centre[:, 0] + cos * centre[:, 1])
    return octave, layer, affine


TILE_COLUMNS = 16  # remap works in 128x128 px blocks: 2x2 tiles of patches close in the Z-order
TILE_ROWS = 511  # cv2.remap needs maps under 32767 px a side
MORTON_CELL = 16.0  # px of the level image per Z-curve cell


def _sampling_maps(affine: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Source coordinates of every 64x64 patch pixel, tiled as a (rows*64, cols*64) grid.

    Patch i sits at grid cell (i // cols, i % cols); unused cells sample far outside (-> 0).
    """
    n = len(affine)
    cols = min(n, TILE_COLUMNS)
    rows = -(-n // cols)
    inv = np.linalg.inv(affine[:, :, :2])                              # patch px -> source px
    origin = -np.einsum("nij,nj->ni", inv, affine[:, :, 2])            # source of patch (0,0)
    inv = np.concatenate([inv, np.zeros((rows * cols - n, 2, 2))]).astype(np.float32)
    origin = np.concatenate([origin, np.full((rows * cols - n, 2), -1e6)]).astype(np.float32)
    ramp = np.arange(RAW_SIZE, dtype=np.float32)
    maps = []
    for axis in range(2):
        # src[axis] = origin + inv[axis,0]*u + inv[axis,1]*v, laid out (rows, v, cols, u)
        cu = inv[:, axis, 0].reshape(rows, 1, cols, 1) * ramp.reshape(1, 1, 1, -1)
        cv = inv[:, axis, 1].reshape(rows, 1, cols, 1) * ramp.reshape(1, -1, 1, 1)
        m = origin[:, axis].reshape(rows, 1, cols, 1) + cu + cv
        maps.append(m.reshape(rows * RAW_SIZE, cols * RAW_SIZE))
    return maps[0], maps[1]


def _untile(tiled: np.ndarray, n: int, size: int) -> np.ndarray:
    """(rows*size, cols*size, C) grid of patches -> (n, C, size, size)."""
    c = tiled.shape[2]
    rows, cols = tiled.shape[0] // size, tiled.shape[1] // size
    tiles = tiled.reshape(rows, size, cols, size, c).transpose(0, 2, 4, 1, 3)
    return tiles.reshape(rows * cols, c, size, size)[:n]


def _sample_level(image: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """All patches of one pyramid level: (n,C,32,32) float32 in [0,1], in ``affine``'s order."""
    chunk = TILE_COLUMNS * TILE_ROWS
    parts = [_sample_tiles(image, affine[s:s + chunk]) for s in range(0, len(affine), chunk)]
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


def _sample_tiles(image: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """One remap over a grid of at most TILE_COLUMNS x TILE_ROWS patches."""
    map_x, map_y = _sampling_maps(affine)
    raw = cv2.remap(image, map_x, map_y, interpolation=cv2.INTER_CUBIC,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    # Patch cells start at multiples of 64, so a 2x area reduction of the whole grid is exactly
    # the per-patch 64 -> 32 INTER_AREA resize.
    small = _as_colour(cv2.resize(raw, (raw.shape[1] // 2, raw.shape[0] // 2),
                                  interpolation=cv2.INTER_AREA))
    np.multiply(small, np.float32(1.0 / 255.0), out=small)
    np.clip(small, 0.0, 1.0, out=small)
    return _untile(small, len(affine), PATCH_SIZE)


def morton_order(xy: np.ndarray, cell: float = MORTON_CELL) -> np.ndarray:
    """Indices that sort (N,2) positions along a Z-curve over cells of ``cell`` px."""
    q = np.clip(np.floor(np.asarray(xy, np.float64) / cell), 0, 0xFFFF).astype(np.uint64)

    def spread(v: np.ndarray) -> np.ndarray:  # 16 bits -> every other bit of 32
        v = (v | (v << np.uint64(8))) & np.uint64(0x00FF00FF)
        v = (v | (v << np.uint64(4))) & np.uint64(0x0F0F0F0F)
        v = (v | (v << np.uint64(2))) & np.uint64(0x33333333)
        return (v | (v << np.uint64(1))) & np.uint64(0x55555555)

    code = spread(q[:, 0]) | (spread(q[:, 1]) << np.uint64(1))
    return np.argsort(code, kind="stable")


def _level_index(pyr: GaussianPyramid, octave: np.ndarray, layer: np.ndarray):
    """Pyramid list indices of each keypoint's level; a keypoint from another image is an error."""
    o_idx = octave - FIRST_OCTAVE
    n_layers = len(pyr.levels[0])
    bad = (o_idx < 0) | (o_idx >= pyr.n_octaves) | (layer < 0) | (layer >= n_layers)
    if bad.any():
        raise ValueError(f"{int(bad.sum())} keypoints name a pyramid level this image does not have")
    return o_idx, layer


def _as_colour(level: np.ndarray) -> np.ndarray:
    return level if level.ndim == 3 else level[:, :, None]


def plan_by_level(pyr: GaussianPyramid, kpts: Keypoints):
    """What every sampler needs: the zeroed (N,C,32,32) output, the (N,2,3) affines, each
    keypoint's position in its level's pixels (N,2), and (level image, keypoint indices) for
    every pyramid level that has keypoints."""
    channels = _as_colour(pyr.levels[0][0]).shape[2]
    out = np.zeros((len(kpts), channels, PATCH_SIZE, PATCH_SIZE), np.float32)
    if len(kpts) == 0:
        return out, np.zeros((0, 2, 3)), np.zeros((0, 2)), []
    octave, layer, affine = patch_affines(kpts)
    o_idx, l_idx = _level_index(pyr, octave, layer)
    level_xy = kpts.xy.astype(np.float64) * np.power(2.0, -octave.astype(np.float64))[:, None]
    group = o_idx * 64 + l_idx
    levels = [(pyr.levels[g // 64][g % 64], np.flatnonzero(group == g)) for g in np.unique(group)]
    return out, affine, level_xy, levels


def extract_patches_from_pyramid(pyr: GaussianPyramid, kpts: Keypoints) -> np.ndarray:
    """(N,C,32,32) patches; C is the pyramid's channel count (3 for colour input)."""
    out, affine, level_xy, levels = plan_by_level(pyr, kpts)
    for image, members in levels:
        members = members[morton_order(level_xy[members])]     # cache-friendly sampling order
        out[members] = _sample_level(image, affine[members])
    return out


def extract_patches(image_bgr: np.ndarray, kpts: Keypoints, initial_blur: bool = True,
                    device: str = "cpu") -> np.ndarray:
    """Build the pyramid of ``image_bgr`` (H,W,3 uint8) and cut (N,3,32,32) patches.

    On "cpu" the OpenCV sampler above runs; on any other torch device (a GPU) the same recipe
    runs through grid_sample (features/patches_torch.py).
    """
    pyr = build_pyramid(image_bgr, initial_blur)
    if str(device).split(":")[0] == "cpu":
        return extract_patches_from_pyramid(pyr, kpts)
    from features.patches_torch import extract_patches_torch
    return extract_patches_torch(pyr, kpts, device)


def extract_patches_loop(pyr: GaussianPyramid, kpts: Keypoints) -> np.ndarray:
    """The same recipe with one cv2.warpAffine + cv2.resize per keypoint (benchmark baseline)."""
    channels = _as_colour(pyr.levels[0][0]).shape[2]
    out = np.zeros((len(kpts), channels, PATCH_SIZE, PATCH_SIZE), np.float32)
    if len(kpts) == 0:
        return out
    octave, layer, affine = patch_affines(kpts)
    o_idx, l_idx = _level_index(pyr, octave, layer)
    for i in range(len(kpts)):
        raw = cv2.warpAffine(pyr.levels[o_idx[i]][l_idx[i]], affine[i], (RAW_SIZE, RAW_SIZE),
                             flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        small = cv2.resize(raw, (PATCH_SIZE, PATCH_SIZE), interpolation=cv2.INTER_AREA)
        out[i] = np.clip(_as_colour(small) / 255.0, 0, 1).transpose(2, 0, 1)
    return out

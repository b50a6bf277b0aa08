"""SIFT settings, the SIFT-consistent pyramid, and the patch recipe."""
import cv2
import numpy as np
import pytest
import torch

import features.patches as patches_module
from features.patches import (extract_patches, extract_patches_from_pyramid, extract_patches_loop,
                              morton_order)
from features.patches_torch import extract_patches_torch
from features.pyramid import build_pyramid, level_sigmas, num_octaves
from features.sift import Keypoints, detect_sift, unpack_octave


def test_octave_counts_match_opencv_rule():
    assert num_octaves(640, 480) == 9
    assert num_octaves(800, 600) == 9
    assert num_octaves(1920, 1080) == 10


def test_pyramid_levels_follow_opencv_blur_cascade(photo_bgr):
    img = photo_bgr[:200, :240]
    pyr = build_pyramid(img, all_levels=True)
    up = cv2.resize(img.astype(np.float32), (480, 400), interpolation=cv2.INTER_LINEAR_EXACT)
    s0 = np.sqrt(1.6 ** 2 - 1.0)
    base = cv2.GaussianBlur(up, (0, 0), s0, sigmaY=s0)
    np.testing.assert_array_equal(pyr.levels[0][0], base)
    sig = level_sigmas()
    np.testing.assert_allclose(sig[1:], [1.2263, 1.5450, 1.9466, 2.4525, 3.0900], atol=1e-4)
    level = base
    for i in range(1, 6):
        level = cv2.GaussianBlur(level, (0, 0), sig[i], sigmaY=sig[i])
        np.testing.assert_array_equal(pyr.levels[0][i], level)
    # next octave starts from layer 3, decimated by 2
    np.testing.assert_array_equal(pyr.levels[1][0], pyr.levels[0][3][::2, ::2])
    # the cascade has the total blur SIFT assumes: layer 2 ~ one blur by sqrt((1.6 k^2)^2 - 1)
    total = np.sqrt((1.6 * 2 ** (2 / 3)) ** 2 - 1.0)
    direct = cv2.GaussianBlur(up, (0, 0), total, sigmaY=total)
    inner = (slice(20, -20), slice(20, -20))
    assert np.abs(direct[inner] - pyr.levels[0][2][inner]).mean() < 0.3


def test_sift_strongest_first_and_capped(photo_bgr):
    k = detect_sift(photo_bgr, max_keypoints=500)
    assert len(k) == 500
    assert np.all(np.diff(k.response) <= 0)
    everything = detect_sift(photo_bgr, max_keypoints=0)
    assert len(everything) > 2000  # permissive thresholds: contrast 0.001, edge 80
    np.testing.assert_array_equal(everything.xy[:500], k.xy)


def _keypoint(x, y, size, angle, octave=-1, layer=1) -> Keypoints:
    packed = (layer << 8) | (octave & 0xFF)
    return Keypoints(np.array([[x, y]], np.float32), np.array([size], np.float32),
                     np.array([angle], np.float32), np.ones(1, np.float32),
                     np.array([packed], np.int32))


def test_unpack_octave_sign():
    o, l = unpack_octave(np.array([(2 << 8) | 255, (1 << 8) | 3]))
    assert o.tolist() == [-1, 3] and l.tolist() == [2, 1]


@pytest.mark.parametrize("angle", [0.0, 90.0])
def test_patch_of_linear_ramp_has_known_values(angle):
    # Channel value 2x: after the 2x upsample the octave -1 image is X - 0.5 at column X, and
    # blurring leaves a ramp unchanged, so the patch values follow from the recipe alone.
    w = 128
    ramp = np.tile(2.0 * np.arange(w, dtype=np.float32), (96, 1))
    img = np.dstack([ramp] * 3).astype(np.uint8)
    kx, ky, size = 64.0, 48.0, 0.5           # step = size * 2 / 2 = 0.5 octave px per patch px
    patches = extract_patches_from_pyramid(build_pyramid(img), _keypoint(kx, ky, size, angle))
    assert patches.shape == (1, 3, 32, 32)
    offsets = 0.5 * (2 * np.arange(32) - 31)
    expected_line = (2 * kx - 0.5 + offsets) / 255
    if angle == 0:
        expected = np.tile(expected_line, (32, 1))        # varies along columns
    else:
        expected = np.tile((2 * kx - 0.5 - offsets)[:, None] / 255, (1, 32))  # along rows
    np.testing.assert_allclose(patches[0, 0], expected, atol=1.0 / 255)


def test_patch_follows_keypoint_rotation(photo_bgr):
    img = photo_bgr[100:356, 100:356]
    h = img.shape[0]
    rot = cv2.rotate(img, cv2.ROTATE_90_CLOCKWISE)     # pixel (x, y) -> (h-1-y, x): a +90 deg turn
    x, y, size, angle = 120.0, 90.0, 3.0, 30.0
    # SIFT reports octave -1 points at (doubled-image px)/2, so under the turn a point moves to
    # (h - 0.5 - y, x), not (h - 1 - y, x): the doubled image's centres sit at 2x + 0.5.
    p0 = extract_patches_from_pyramid(build_pyramid(img), _keypoint(x, y, size, angle))
    p1 = extract_patches_from_pyramid(build_pyramid(rot), _keypoint(h - 0.5 - y, x, size, angle + 90))
    assert np.abs(p0 - p1).mean() < 1e-3
    assert np.abs(p0 - p1).max() < 0.03
    p_wrong = extract_patches_from_pyramid(build_pyramid(rot), _keypoint(h - 0.5 - y, x, size, angle))
    assert np.abs(p0 - p_wrong).mean() > 10 * np.abs(p0 - p1).mean()


def test_vectorised_patches_equal_the_per_keypoint_loop(photo_bgr):
    k = detect_sift(photo_bgr, 800)
    pyr = build_pyramid(photo_bgr)
    fast, slow = extract_patches_from_pyramid(pyr, k), extract_patches_loop(pyr, k)
    assert fast.shape == (800, 3, 32, 32) and fast.dtype == np.float32
    assert 0.0 <= fast.min() and fast.max() <= 1.0
    assert np.abs(fast - slow).mean() < 1e-4
    assert np.abs(fast - slow).max() < 0.03   # OpenCV quantises coordinates to 1/32 px


def test_patches_split_over_several_remap_calls_are_unchanged(photo_bgr, monkeypatch):
    k = detect_sift(photo_bgr, 300)
    pyr = build_pyramid(photo_bgr)
    whole = extract_patches_from_pyramid(pyr, k)
    monkeypatch.setattr(patches_module, "TILE_ROWS", 2)     # 32 patches per remap call
    monkeypatch.setattr(patches_module, "TILE_COLUMNS", 16)
    np.testing.assert_array_equal(extract_patches_from_pyramid(pyr, k), whole)


def test_morton_order_is_a_local_permutation():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 1000, (5000, 2))
    order = morton_order(xy)
    assert np.array_equal(np.sort(order), np.arange(5000))
    step = np.linalg.norm(np.diff(xy[order], axis=0), axis=1)
    assert np.median(step) < 0.1 * np.median(np.linalg.norm(np.diff(xy, axis=0), axis=1))
    # A 2x2 block of cells is visited before the next block: Z-curve order of the cells.
    corners = np.array([[17.0, 17.0], [1.0, 17.0], [17.0, 1.0], [1.0, 1.0]])
    assert morton_order(corners).tolist() == [3, 2, 1, 0]


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="no CUDA device"))])
def test_grid_sample_patches_equal_the_per_keypoint_loop(photo_bgr, device):
    k = detect_sift(photo_bgr, 400)
    pyr = build_pyramid(photo_bgr)
    fast, slow = extract_patches_torch(pyr, k, device), extract_patches_loop(pyr, k)
    assert fast.shape == (400, 3, 32, 32) and fast.dtype == np.float32
    assert 0.0 <= fast.min() and fast.max() <= 1.0
    assert np.abs(fast - slow).mean() < 1e-4
    assert np.abs(fast - slow).max() < 0.03   # OpenCV quantises coordinates to 1/32 px


def test_grid_sample_patches_of_a_keypoint_near_the_border_read_zeros():
    img = np.full((80, 100, 3), 200, np.uint8)
    pyr = build_pyramid(img)
    kp = _keypoint(2.0, 2.0, 6.0, 30.0)                       # most of the patch lies outside
    torch_patch = extract_patches_torch(pyr, kp, "cpu")
    np.testing.assert_allclose(torch_patch, extract_patches_loop(pyr, kp), atol=0.03)
    assert torch_patch[0, :, 0, 0].max() == 0.0 and torch_patch.max() > 0.5


def test_extract_patches_picks_the_sampler_by_device(photo_bgr, monkeypatch):
    k = detect_sift(photo_bgr, 50)
    calls = []
    monkeypatch.setattr("features.patches_torch.extract_patches_torch",
                        lambda pyr, kpts, device: calls.append(device) or np.zeros(1))
    extract_patches(photo_bgr, k, device="cpu")
    assert calls == []
    extract_patches(photo_bgr, k, device="meta")
    assert calls == ["meta"]


def test_keypoint_from_a_missing_level_is_an_error(photo_bgr):
    pyr = build_pyramid(photo_bgr[:100, :100])
    with pytest.raises(ValueError, match="pyramid level"):
        extract_patches_from_pyramid(pyr, _keypoint(10, 10, 2, 0, octave=9, layer=1))

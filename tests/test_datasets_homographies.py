"""Homography sampler ranges, reproducibility, overlap guard, warping and rescaling."""
import dataclasses

import cv2
import numpy as np
import pytest

from datasets.homographies import (TEST_PRESET, TRAIN_PRESET, coverage, folds_image,
                                   sample_homography, scale_homography, warp_points)

W, H_ = 640, 480


def decompose(H):
    """Split H = A · P into perspective row (px, py), zoom, aspect, rotation (deg), A."""
    p = H[2, :2]
    P = np.eye(3)
    P[2, :2] = p
    A = H @ np.linalg.inv(P)
    U, s, Vt = np.linalg.svd(A[:2, :2])
    R = U @ Vt   # orthogonal polar factor = the in-plane rotation (the shear part is symmetric)
    return p, s[0], s[1] / s[0], np.degrees(np.arctan2(R[1, 0], R[0, 0])), A


@pytest.mark.parametrize("preset", [TRAIN_PRESET, TEST_PRESET], ids=["train", "test"])
@pytest.mark.parametrize("guard", [True, False])
def test_sampler_stays_within_ranges(preset, guard):
    preset = dataclasses.replace(preset, overlap_guard=guard)
    rng = np.random.default_rng(1)
    centre = np.array([W // 2, H_ // 2], float)
    rows = []
    for _ in range(400):
        H = sample_homography(W, H_, preset, rng)
        p, zoom, aspect, theta, A = decompose(H)
        np.testing.assert_allclose(A[2], [0, 0, 1], atol=1e-12)
        t = warp_points(A, centre[None])[0] - centre
        rows.append((*p, zoom, aspect, theta, *t))
    px, py, zoom, aspect, theta, tx, ty = np.array(rows).T
    eps = 1e-9
    assert zoom.min() >= 1 - eps and zoom.max() <= 2.2 + eps
    assert zoom.min() < 1.15 and zoom.max() > 2.05           # the whole range is used
    assert aspect.min() >= 0.96 - eps and aspect.max() <= 1 + eps
    assert np.abs(theta).max() <= 25 + eps and np.abs(theta).max() > 22
    # translation ≤ 0.6·size, plus the small centre shift of the shear (≤ 2.2·0.04·|c|)
    slack = 2.2 * 0.04 * np.linalg.norm(centre) + 1
    assert np.abs(tx).max() <= 0.6 * W + slack and np.abs(ty).max() <= 0.6 * H_ + slack
    assert tx.min() < -0.3 * W and tx.max() > 0.3 * W      # both signs occur
    assert ty.min() < -0.3 * H_ and ty.max() > 0.3 * H_
    if preset.perspective == 0:
        assert np.all(px == 0) and np.all(py == 0)
    else:
        std = np.concatenate([px, py]).std()
        assert 0.85 * 0.0004 < std < 1.15 * 0.0004          # Normal(0, 0.0008 / 2)


def test_same_seed_same_homography():
    a = [sample_homography(W, H_, TEST_PRESET, np.random.default_rng(7)) for _ in range(2)]
    b = sample_homography(W, H_, TEST_PRESET, np.random.default_rng(8))
    np.testing.assert_array_equal(a[0], a[1])
    assert not np.allclose(a[0], b)
    assert a[0].dtype == np.float64 and a[0].shape == (3, 3) and a[0][2, 2] == 1


def test_overlap_guard_rejects_bad_views():
    # At 1280x720 the test preset's pixel-scaled perspective folds ~5% of views; the
    # translation leaves some views with little overlap.
    w, h = 1280, 720
    off = dataclasses.replace(TEST_PRESET, overlap_guard=False)

    def bad_count(preset):
        rng = np.random.default_rng(3)
        Hs = [sample_homography(w, h, preset, rng) for _ in range(300)]
        return sum(folds_image(H, w, h) or coverage(H, w, h) < TEST_PRESET.min_coverage for H in Hs)

    assert bad_count(off) > 5
    assert bad_count(TEST_PRESET) == 0


def test_warp_points_matches_opencv():
    H = sample_homography(W, H_, TEST_PRESET, np.random.default_rng(0))
    pts = np.random.default_rng(1).uniform(0, 400, size=(50, 2))
    expected = cv2.perspectiveTransform(pts[None], H)[0]
    np.testing.assert_allclose(warp_points(H, pts), expected, atol=1e-9)
    shift = np.array([[1, 0, 3], [0, 1, -2], [0, 0, 1.0]])
    np.testing.assert_allclose(warp_points(shift, [[1, 1]]), [[4, -1]])


def blob_image(size, centre, sigma=2.5):
    w, h = size
    y, x = np.mgrid[0:h, 0:w]
    g = np.exp(-((x - centre[0]) ** 2 + (y - centre[1]) ** 2) / (2 * sigma ** 2))
    return np.dstack([g * 255] * 3).astype(np.float32)


def centroid(image):
    g = image[..., 0].astype(np.float64)
    y, x = np.mgrid[0:g.shape[0], 0:g.shape[1]]
    return np.array([(g * x).sum(), (g * y).sum()]) / g.sum()


@pytest.mark.parametrize("dst", [(600, 450), (200, 150)], ids=["upscale", "downscale"])
def test_scaled_homography_tracks_a_point_through_warp_and_resize(dst):
    """Warp at original size then resize, vs the rescaled H applied to resized coordinates."""
    src, p = (400, 300), np.array([173.3, 121.7])
    c, s = np.cos(0.3) * 1.4, np.sin(0.3) * 1.4
    H = np.array([[c, -s, 60.0], [s, c, -80.0], [0, 0, 1]])       # affine: centroids are exact
    warped = cv2.warpPerspective(blob_image(src, p), H, src)
    resized = cv2.resize(warped, dst, interpolation=cv2.INTER_AREA)
    scale = (dst[0] / src[0], dst[1] / src[1])
    p_resized = (p + 0.5) * scale - 0.5                           # pixel-centre convention
    measured = centroid(resized)
    exact = warp_points(scale_homography(H, scale, scale), p_resized[None])[0]
    assert np.linalg.norm(measured - exact) < 0.05
    plain = warp_points(scale_homography(H, scale, scale, half_pixel=False), (p * scale)[None])[0]
    assert np.linalg.norm(measured - plain) > 0.1                 # the reference's plain diag is off


class FixedDraws:
    """Stand-in generator: uniform() returns u * high, random() returns the next listed value."""

    def __init__(self, u, coins):
        self.u, self.coins = u, list(coins)

    def uniform(self, low, high):
        return low + self.u * (high - low)

    def random(self):
        return self.coins.pop(0)


@pytest.mark.parametrize("coins, crossing, expected", [
    ((0.9, 0.9), "left", (+1, +1)),     # left/top rule, patch crosses left/top: move right/down
    ((0.9, 0.9), "none", (-1, -1)),     # left/top rule, no crossing: move left/up
    ((0.1, 0.1), "none", (+1, +1)),     # right/bottom rule, inside: move right/down
    ((0.1, 0.1), "right", (-1, -1)),    # right/bottom rule, crosses right/bottom: move left/up
])
def test_translation_sign_rules(coins, crossing, expected):
    from datasets.homographies import _translation
    corners = {"left": [[-5, -5], [100, 100]], "none": [[10, 10], [100, 100]],
               "right": [[10, 10], [700, 500]]}[crossing]
    T = _translation(TRAIN_PRESET, W, H_, np.array(corners, float), FixedDraws(0.5, coins))
    assert T[0, 2] == expected[0] * int(0.3 * W) and T[1, 2] == expected[1] * int(0.3 * H_)

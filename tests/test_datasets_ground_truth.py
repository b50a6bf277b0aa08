"""Ground-truth matches under a homography, correctness of matches, and patch pairs."""
import numpy as np
import pytest
import torch

from datasets.ground_truth import correct_matches, gt_matches
from datasets.homographies import warp_points
from datasets.patch_pairs import positive_patch_pairs

SIZE = (640, 480)
c, s = np.cos(0.2), np.sin(0.2)
H_KNOWN = np.array([[c, -s, 40.0], [s, c, -10.0], [0, 0, 1]])


def grid_points(step=20):
    xs, ys = np.meshgrid(np.arange(200, 420, step), np.arange(150, 330, step))
    return np.stack([xs.ravel(), ys.ravel()], 1).astype(float)


def test_exact_and_perturbed_correspondences():
    kpts0 = grid_points()
    perm = np.random.default_rng(0).permutation(len(kpts0))
    kpts1 = warp_points(H_KNOWN, kpts0)[perm]
    noise = np.random.default_rng(1).uniform(-1, 1, size=kpts1.shape)   # < 3 px: still matched
    far = np.zeros(len(kpts1), bool)
    far[:10] = True
    noise[far] = [5.0, 0.0]                                             # 5 px: no longer matched
    gt0, gt1 = gt_matches(kpts0, kpts1 + noise, H_KNOWN, SIZE, SIZE)
    expected = np.argsort(perm)                                          # kpts1[expected[i]] ↔ kpts0[i]
    ok = ~far[expected]
    np.testing.assert_array_equal(gt0[ok], expected[ok])
    assert (gt0[~ok] == -1).all() and (gt1[far] == -1).all()
    np.testing.assert_array_equal(gt1[gt0[ok]], np.flatnonzero(ok))      # consistent both ways
    exact0, _ = gt_matches(kpts0, kpts1, H_KNOWN, SIZE, SIZE)
    np.testing.assert_array_equal(exact0, expected)


def test_keypoints_outside_the_other_image_are_unmatched():
    shift = np.array([[1, 0, 100.0], [0, 1, 0], [0, 0, 1]])
    # (600, 50) projects to (700, 50), outside image 1, though kpts1 has a point there.
    # kpts1 (98, 100) comes back to (-2, 100), outside image 0, though kpts0 has a point there.
    kpts0 = np.array([[600, 50], [-2, 100], [300, 200]], float)
    kpts1 = np.array([[700, 50], [98, 100], [400, 200]], float)
    gt0, gt1 = gt_matches(kpts0, kpts1, shift, SIZE, SIZE)
    np.testing.assert_array_equal(gt0, [-1, -1, 2])
    np.testing.assert_array_equal(gt1, [-1, -1, 2])
    reference, _ = gt_matches(kpts0, kpts1, shift, SIZE, SIZE, check_visibility=False)
    np.testing.assert_array_equal(reference, [0, 1, 2])        # the reference has no such test


def test_mutual_nearest_neighbour_and_second_pass():
    identity = np.eye(3)
    kpts0 = np.array([[100.0, 100], [102.0, 100]])       # A, B
    kpts1 = np.array([[101.2, 100], [102.9, 100]])       # X (nearest to both), Y
    gt0, gt1 = gt_matches(kpts0, kpts1, identity, SIZE, SIZE)
    np.testing.assert_array_equal(gt0, [-1, 0])          # only B-X is mutual
    np.testing.assert_array_equal(gt1, [1, -1])
    gt0, gt1 = gt_matches(kpts0, kpts1, identity, SIZE, SIZE, n_iters=2)
    np.testing.assert_array_equal(gt0, [1, 0])           # A-Y (2.9 px) in the second pass
    gt0, _ = gt_matches(kpts0, kpts1, identity, SIZE, SIZE, thresh=2.5, n_iters=2)
    np.testing.assert_array_equal(gt0, [-1, 0])


def test_matches_brute_force_mutual_nn():
    rng = np.random.default_rng(2)
    kpts0 = rng.uniform(0, 639, size=(1500, 2))
    H = np.array([[1.2, 0.1, -50], [-0.05, 1.1, -20], [1e-4, -5e-5, 1.0]])
    kpts1 = rng.uniform(0, 639, size=(1400, 2)) * [1, 0.75]
    gt0, gt1 = gt_matches(kpts0, kpts1, H, SIZE, SIZE)
    proj = warp_points(H, kpts0)
    d = np.linalg.norm(proj[:, None] - kpts1[None], axis=2)
    vis0 = (proj >= -0.5).all(1) & (proj[:, 0] <= 639.5) & (proj[:, 1] <= 479.5)
    back = warp_points(np.linalg.inv(H), kpts1)
    vis1 = (back >= -0.5).all(1) & (back[:, 0] <= 639.5) & (back[:, 1] <= 479.5)
    d[~vis0] = np.inf
    d[:, ~vis1] = np.inf
    j = d.argmin(1)
    i = d.argmin(0)
    expected = np.where((i[j] == np.arange(len(kpts0))) & (d[np.arange(len(kpts0)), j] < 3), j, -1)
    np.testing.assert_array_equal(gt0, expected)
    assert (gt0 >= 0).sum() > 50


def test_large_inputs_and_empty_inputs():
    rng = np.random.default_rng(3)
    kpts0 = rng.uniform(0, 639, size=(10_000, 2)) * [1, 0.75]
    gt0, gt1 = gt_matches(kpts0, warp_points(H_KNOWN, kpts0), H_KNOWN, SIZE, SIZE)
    assert gt0.shape == (10_000,) and (gt0 >= 0).sum() > 5000
    gt0, gt1 = gt_matches(np.zeros((0, 2)), kpts0[:5], H_KNOWN, SIZE, SIZE)
    assert gt0.shape == (0,) and (gt1 == -1).all()


def test_correct_matches_both_forms():
    kpts0 = grid_points()[:5]
    kpts1 = warp_points(H_KNOWN, kpts0)
    kpts1[1] += [2.0, 2.0]     # 2.83 px: correct
    kpts1[2] += [3.0, 0.0]     # 3 px: not (strict)
    matches0 = np.array([0, 1, 2, -1, 3])
    np.testing.assert_array_equal(correct_matches(kpts0, kpts1, matches0, H_KNOWN),
                                  [True, True, False, False, False])
    pairs = np.array([[0, 0], [4, 4], [4, 3]])
    np.testing.assert_array_equal(correct_matches(kpts0, kpts1, pairs, H_KNOWN), [True, True, False])


@pytest.mark.parametrize("to_torch", [False, True])
def test_positive_patch_pairs(to_torch):
    patches0 = np.arange(4, dtype=np.float32)[:, None, None, None] * np.ones((4, 3, 32, 32), np.float32)
    patches1 = 10 + np.arange(3, dtype=np.float32)[:, None, None, None] * np.ones((3, 3, 32, 32), np.float32)
    gt0 = np.array([2, -1, 0, -1])
    if to_torch:
        patches0, patches1, gt0 = map(torch.from_numpy, (patches0, patches1, gt0))
    pairs = positive_patch_pairs(patches0, patches1, gt0)
    assert tuple(pairs.shape) == (2, 2, 3, 32, 32) and type(pairs) is type(patches0)
    values = np.asarray(pairs[:, :, 0, 0, 0])
    np.testing.assert_array_equal(values, [[0, 12], [2, 10]])
    sub = positive_patch_pairs(patches0, patches1, gt0, max_pairs=1, rng=np.random.default_rng(0))
    assert sub.shape[0] == 1
    none = positive_patch_pairs(patches0, patches1, gt0 * 0 - 1)
    assert tuple(none.shape) == (0, 2, 3, 32, 32)


def test_correct_ends_agrees_with_correct_matches_and_judges_moved_ends():
    from datasets.ground_truth import correct_ends, correct_matches
    from matching.pipeline import match_endpoints
    rng = np.random.default_rng(3)
    H = np.array([[1.0, 0.0, 4.0], [0.0, 1.0, -2.0], [0.0, 0.0, 1.0]])
    k0 = rng.uniform(0, 100, (30, 2))
    k1 = k0 + np.array([4.0, -2.0]) + rng.uniform(-5, 5, (30, 2))
    matches = np.where(rng.random(30) < 0.7, np.arange(30), -1)
    ends = match_endpoints(k1, matches)
    np.testing.assert_array_equal(correct_ends(k0, ends, H), correct_matches(k0, k1, matches, H))
    assert not correct_ends(k0, ends, H)[matches < 0].any()
    moved = ends.copy()
    moved[matches >= 0] = k0[matches >= 0] + np.array([4.0, -2.0])    # refined onto the truth
    assert correct_ends(k0, moved, H).sum() == (matches >= 0).sum()

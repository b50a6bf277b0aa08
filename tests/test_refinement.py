"""Sub-pixel refinement of matched points (matching/refinement.py) with known answers: a
textured image under a known homography, matches put up to 2.5 px off, an estimate of H
that is itself 1.5 px off."""
import cv2
import numpy as np
import pytest

from matching.refinement import REFINE_RADIUS, homography_jacobian, refine_matches

H_TRUE = np.array([[0.9, 0.1, 20.0], [-0.08, 1.05, 10.0], [1e-4, -5e-5, 1.0]])


def _texture(seed=0, shape=(240, 320)):
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur((rng.random(shape) * 255).astype(np.float32), (0, 0), 2.0)


def _scene(n=200, seed=0):
    img0 = _texture(seed)
    img1 = cv2.warpPerspective(img0, H_TRUE, (320, 240), flags=cv2.INTER_LINEAR)
    rng = np.random.default_rng(seed + 1)
    p0 = rng.uniform(40, 200, (n, 2))
    true1 = cv2.perspectiveTransform(p0.reshape(-1, 1, 2), H_TRUE).reshape(-1, 2)
    off = true1 + rng.uniform(-2.5, 2.5, true1.shape)
    H_est = H_TRUE.copy()
    H_est[0, 2] += 1.5
    return img0, img1, p0, true1, off, H_est


def test_jacobian_matches_finite_differences():
    p = np.array([[50.0, 80.0], [200.0, 30.0]])
    J = homography_jacobian(H_TRUE, p)
    eps = 1e-4
    for c in (0, 1):
        d = np.zeros(2)
        d[c] = eps
        plus = cv2.perspectiveTransform((p + d).reshape(-1, 1, 2), H_TRUE).reshape(-1, 2)
        minus = cv2.perspectiveTransform((p - d).reshape(-1, 1, 2), H_TRUE).reshape(-1, 2)
        np.testing.assert_allclose(J[:, :, c], (plus - minus) / (2 * eps), rtol=1e-5, atol=1e-7)


def test_offset_matches_move_onto_the_true_projection():
    img0, img1, p0, true1, off, H_est = _scene()
    r = refine_matches(img0, img1, p0, off, H_est)
    before = np.linalg.norm(off - true1, axis=1)
    after = np.linalg.norm(r.points1 - true1, axis=1)
    assert r.moved.mean() > 0.9
    assert np.median(after[r.moved]) < 0.05 and after[r.moved].max() < 0.3
    np.testing.assert_array_equal(r.points1[~r.moved], off[~r.moved])   # the rest stay put
    assert before.mean() > 1.0


def test_flat_image_border_and_empty_input_leave_points_alone():
    img0, img1, p0, _, off, H_est = _scene(n=20)
    flat = np.full_like(img1, 128.0)
    r = refine_matches(img0, flat, p0, off, H_est)                  # nothing to correlate with
    assert not r.moved.any() and np.array_equal(r.points1, off)
    edge = np.array([[2.0, 3.0], [318.0, 120.0]])                  # patches leave the image
    r = refine_matches(img0, img1, edge, edge, np.eye(3))
    assert not r.moved.any() and np.isfinite(r.points1).all()
    r = refine_matches(img0, img1, np.zeros((0, 2)), np.zeros((0, 2)), H_est)
    assert r.points1.shape == (0, 2) and r.moved.shape == (0,)


def test_float64_images_refine_as_float32_ones_do():
    img0, img1, p0, _, off, H_est = _scene(n=30)
    want = refine_matches(img0, img1, p0, off, H_est)
    got = refine_matches(img0.astype(np.float64), img1.astype(np.float64), p0, off, H_est)
    np.testing.assert_array_equal(got.points1, want.points1)


@pytest.mark.parametrize("change, says", [
    (lambda a: {**a, "image1": np.dstack([a["image1"]] * 3)},
     r"image1 must be an \(H, W\) grey image \(gray_intensities gives one\), got shape"),
    (lambda a: {**a, "H": None}, r"H must be a 3x3 homography \(image 0 -> image 1\), got None"),
    (lambda a: {**a, "H": np.eye(2)}, r"H must be a 3x3 homography .*got \(2, 2\)"),
    (lambda a: {**a, "pts1": a["pts1"][:-1]}, "pts0 holds 5 points and pts1 4")])
def test_refine_refuses_inputs_it_cannot_use_by_name(change, says):
    """A BGR image, no homography or unequal point lists failed in numpy or OpenCV."""
    img0, img1, p0, _, off, H_est = _scene(n=5)
    args = dict(image0=img0, image1=img1, pts0=p0, pts1=off, H=H_est)
    with pytest.raises(ValueError, match=says):
        refine_matches(**change(args))


def test_wrong_matches_are_not_dragged_onto_something_else():
    """A partner 30 px from the truth has no peak within the search window that passes."""
    img0, img1, p0, true1, _, H_est = _scene(n=100, seed=3)
    wrong = true1 + 30.0
    r = refine_matches(img0, img1, p0, wrong, H_est)
    moved_to = np.linalg.norm(r.points1 - true1, axis=1)
    assert (moved_to > 20).all()                                   # never pulled to the truth
    assert r.moved.mean() < 0.2


@pytest.mark.parametrize("radius", [3, REFINE_RADIUS])
def test_gain_and_offset_changes_between_views_cost_nothing(radius):
    img0, img1, p0, true1, off, H_est = _scene(n=60, seed=5)
    r = refine_matches(img0, 0.6 * img1 + 40.0, p0, off, H_est, radius=radius)
    after = np.linalg.norm(r.points1 - true1, axis=1)
    assert r.moved.mean() > 0.8 and np.median(after[r.moved]) < 0.1


def test_sweep_benchmark_scores_a_cached_prediction_and_refuses_a_bare_folder(tmp_path):
    """benchmarks/refinement_sweep.py: a prediction whose image-1 points are up to 2.5 px off
    and whose H is off too scores better refined; a folder without a cache is exit 2."""
    import importlib.util
    from pathlib import Path
    from evaluation.metrics import corner_error
    path = Path(__file__).resolve().parent.parent / "benchmarks" / "refinement_sweep.py"
    spec = importlib.util.spec_from_file_location("refinement_sweep", path)
    sweep = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sweep)
    img0, img1, p0, _, off, H_est = _scene(n=80, seed=7)
    z = dict(keypoints0=p0.astype(np.float32), keypoints1=off.astype(np.float32),
             matches=np.arange(80), homography=H_est, H_true=H_TRUE, size0=np.array([320, 240]))
    (refined, every, refit), = sweep.pair_errors(z, (img0, img1), [dict(radius=7, search=4)])
    plain = corner_error(H_est, H_TRUE, 320, 240)
    assert max(refined, every, refit) < 0.1 < 1.0 < plain
    z["homography"] = np.full((3, 3), np.nan)                     # a failed prediction stays one
    assert sweep.pair_errors(z, (img0, img1), [dict()]) == [(np.inf,) * 3]
    assert sweep.main([str(tmp_path)]) == 2

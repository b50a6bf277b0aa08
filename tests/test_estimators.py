"""The selectable robust homography fit (matching.ransac.ESTIMATORS, --estimator)."""
import json
from dataclasses import replace

import cv2
import numpy as np
import pytest

from evaluation.cache import prediction_settings
from evaluation.metrics import corner_error
from matching.pipeline import MatchOptions, Matcher
from matching.ransac import ESTIMATORS, ransac_homography

H_TRUE = np.array([[1.1, 0.05, 10], [-0.03, 0.95, -5], [1e-4, 2e-5, 1]])


def _project(p: np.ndarray, H: np.ndarray) -> np.ndarray:
    q = np.c_[p, np.ones(len(p))] @ H.T
    return q[:, :2] / q[:, 2:]


@pytest.mark.parametrize("estimator", sorted(ESTIMATORS))
def test_every_estimator_recovers_a_known_homography_and_repeats(estimator):
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 500, (200, 2))
    q = _project(p, H_TRUE)
    q[:40] += rng.uniform(20, 50, (40, 2))        # 20 % gross outliers
    r = ransac_homography(p, q, estimator=estimator)
    assert not r.inliers[:40].any() and r.inliers[40:].all()
    assert corner_error(r.H, H_TRUE, 500, 500) < 0.01       # exact inliers: an exact fit
    again = ransac_homography(p, q, estimator=estimator)
    np.testing.assert_array_equal(r.H, again.H)
    np.testing.assert_array_equal(r.inliers, again.inliers)
    too_few = ransac_homography(p[:3], q[:3], estimator=estimator)
    assert too_few.H is None and too_few.inliers.shape == (3,)


@pytest.mark.parametrize("estimator", ["lo-ransac", "gc-ransac", "magsac"])
def test_degenerate_matches_give_no_homography(estimator):
    same = np.zeros((6, 2))
    line = np.c_[np.arange(10.0), np.arange(10.0)]
    for pts in (same, line):
        r = ransac_homography(pts, pts[::-1].copy(), estimator=estimator)
        assert r.H is None and not r.inliers.any()


def test_the_pipeline_uses_the_estimator_and_only_it_changes_the_prediction_key():
    from evaluation.sets import sample_image
    img = cv2.resize(sample_image("astronaut"), (320, 240), interpolation=cv2.INTER_AREA)
    H = np.array([[0.95, 0.08, 12.0], [-0.05, 1.02, 6.0], [1e-4, 0.0, 1.0]])
    warped = cv2.warpPerspective(img, H, (320, 240))
    opts = MatchOptions(method="ssn", max_keypoints=300)
    plain = Matcher(opts).match(img, warped)
    magsac = Matcher(replace(opts, estimator="magsac")).match(img, warped)
    np.testing.assert_array_equal(plain.matches, magsac.matches)   # the matcher's output is kept
    valid = np.flatnonzero(magsac.matches >= 0)
    direct = ransac_homography(magsac.keypoints0[valid],
                               magsac.keypoints1[magsac.matches[valid]], estimator="magsac")
    np.testing.assert_array_equal(magsac.H, direct.H)
    np.testing.assert_array_equal(magsac.inliers[valid], direct.inliers)
    assert corner_error(magsac.H, H, 320, 240) < 1.0

    key = lambda o: json.dumps(prediction_settings("ssn", o, "w"), sort_keys=True)  # noqa: E731
    assert "estimator" not in prediction_settings("ssn", opts, "w")["options"]  # keys as before
    assert key(opts) != key(replace(opts, estimator="magsac"))
    with pytest.raises(ValueError, match="unknown estimator 'lmeds'"):
        replace(opts, estimator="lmeds").validate()
    with pytest.raises(ValueError, match="unknown estimator"):
        ransac_homography(np.zeros((8, 2)), np.zeros((8, 2)), estimator="lmeds")


def test_evaluate_names_the_estimator_in_its_table(tmp_path):
    import evaluate
    args = ["--set", "samples", "--methods", "ssn", "--limit", "2", "--max_keypoints", "256",
            "--no_progress", "--pictures", "0", "--cache_dir", str(tmp_path / "cache")]
    assert evaluate.main([*args, "--output", str(tmp_path / "ransac")]) == 0
    assert evaluate.main([*args, "--output", str(tmp_path / "magsac"),
                          "--estimator", "magsac"]) == 0
    plain = (tmp_path / "ransac" / "auc.md").read_text()
    magsac = (tmp_path / "magsac" / "auc.md").read_text()
    assert "Homography by RANSAC (3 px)" in plain and "Not the paper's protocol" not in plain
    assert "Homography by MAGSAC++ (OpenCV USAC_MAGSAC) (3 px)" in magsac
    assert "H estimated by MAGSAC++" in magsac


def test_the_ransac_seed_reaches_opencv_and_the_prediction_key():
    """--ransac_seed: seed 0 is OpenCV's fit of the matches as given; another seed fits them
    in a shuffled order (OpenCV's own generator has a fixed state), which moves the result
    where RANSAC's draws matter (here: few iterations, two thirds outliers); inliers come back
    in the given order; the same seed repeats. The seed is the key's ransac.seed, so the
    protocol's seed 0 keeps the keys predictions were cached under."""
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 300, (120, 2))
    q = _project(p, H_TRUE) + rng.normal(0, 1.2, (120, 2))      # noisy inliers
    q[:80] = rng.uniform(0, 300, (80, 2))                          # and outliers
    plain = cv2.findHomography(p, q, cv2.RANSAC, 3.0, maxIters=20, confidence=0.995)
    zero = ransac_homography(p, q, seed=0, iterations=20)
    np.testing.assert_array_equal(zero.H, plain[0])
    np.testing.assert_array_equal(zero.inliers, plain[1].ravel().astype(bool))
    fits = [ransac_homography(p, q, seed=s, iterations=20) for s in range(1, 6)]
    assert any(f.num_inliers != zero.num_inliers for f in fits)
    again = ransac_homography(p, q, seed=3, iterations=20)
    np.testing.assert_array_equal(again.H, fits[2].H)
    np.testing.assert_array_equal(again.inliers, fits[2].inliers)
    for f in fits:        # the inlier mask is over the matches in their given order
        assert f.num_inliers and (np.linalg.norm(_project(p[f.inliers], f.H) - q[f.inliers],
                                                 axis=1) < 3.0).all()
    opts = MatchOptions(method="ssn", max_keypoints=300)
    settings = prediction_settings("ssn", opts, "w")
    assert "ransac_seed" not in settings["options"] and settings["ransac"]["seed"] == 0
    assert prediction_settings("ssn", replace(opts, ransac_seed=4), "w")["ransac"]["seed"] == 4


def test_evaluate_names_another_ransac_seed(tmp_path):
    import evaluate
    args = ["--set", "samples", "--methods", "ssn", "--limit", "1", "--max_keypoints", "256",
            "--no_progress", "--pictures", "0", "--cache_dir", str(tmp_path / "cache"),
            "--output", str(tmp_path / "seed1"), "--ransac_seed", "1"]
    assert evaluate.main(args) == 0
    assert "RANSAC seeded with 1 instead of the protocol's 0" in (
        tmp_path / "seed1" / "auc.md").read_text()

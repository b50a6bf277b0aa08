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

"""Corner error, AUC under both failure conventions, AMN, precision/recall."""
import math

import numpy as np
import pytest

from evaluation.metrics import (auc_table, average_match_number, corner_error, homography_auc,
                                match_precision_recall, pose_auc)


def test_corner_error_known_cases():
    H_true = np.array([[1.1, 0.1, 5], [0, 0.9, -3], [1e-4, 0, 1.0]])
    shift = np.array([[1, 0, 3], [0, 1, 4], [0, 0, 1.0]])
    assert corner_error(shift, np.eye(3), 800, 600) == pytest.approx(5.0)
    assert corner_error(H_true, H_true, 800, 600) == 0.0
    assert corner_error(2.5 * H_true, H_true, 800, 600) == pytest.approx(0.0, abs=1e-9)  # scale-free
    assert corner_error(None, H_true, 800, 600) == math.inf
    assert corner_error(np.full((3, 3), np.nan), H_true, 800, 600) == math.inf
    # zoom x2 about the origin: corner errors 0, 800, 1000, 600 -> mean 600
    assert corner_error(np.diag([2.0, 2.0, 1.0]), np.eye(3), 800, 600) == pytest.approx(600.0)


def test_pose_auc_hand_computed():
    # one error of 2.5 at t=5: area = 0.5*2.5*1 + 2.5*1 = 3.75 -> 75 %
    assert pose_auc([2.5], [5]) == pytest.approx([75.0])
    assert pose_auc([0.0, 0.0], [5, 10]) == pytest.approx([100.0, 100.0])
    # errors 1, 2 and two failures, t=5: recall .25 at 1, .5 at 2, then flat at .5:
    # 0.5*.25*1 + 0.5*(.25+.5)*1 + .5*3 = 2.0 -> 40 %
    assert pose_auc([1.0, np.inf, 2.0, np.inf], [5]) == pytest.approx([40.0])
    # t=1.5 cuts between 1 and 2: 0.5*.25*1 + .25*.5 = .25 -> 16.67 %
    assert pose_auc([1.0, np.inf, 2.0, np.inf], [1.5]) == pytest.approx([100 / 6])
    assert pose_auc([30.0, 40.0], [5, 10, 25]) == [0.0, 0.0, 0.0]
    assert pose_auc([np.nan, 1.0], [5]) == pose_auc([np.inf, 1.0], [5])
    assert all(math.isnan(v) for v in pose_auc([], [5, 10]))


def test_both_failure_conventions():
    errors = [1.0, 2.0, np.inf, np.inf]
    assert homography_auc(errors, drop_failures=False, thresholds=[5]) == pytest.approx([40.0])
    # dropped: recall .5 at 1, 1 at 2, flat to 5: .25 + .75 + 3 = 4 -> 80 %
    assert homography_auc(errors, drop_failures=True, thresholds=[5]) == pytest.approx([80.0])
    table = auc_table(errors, thresholds=(5,))
    assert table.n_pairs == 4 and table.n_failed == 2
    assert table.failures_as_inf == pytest.approx([40.0]) and table.failures_dropped == pytest.approx([80.0])
    text = table.format()
    assert "failures as inf" in text and "failures dropped [reference]" in text and "80.00" in text
    only_failures = auc_table([np.inf, np.inf])
    assert only_failures.failures_as_inf == [0.0, 0.0, 0.0]
    assert all(math.isnan(v) for v in only_failures.failures_dropped)


def test_amn_and_precision_recall():
    assert average_match_number([10, 0, 20]) == pytest.approx(10.0)
    assert math.isnan(average_match_number([]))
    matches0 = np.array([1, 2, -1, -1, 0])
    gt0 = np.array([1, 0, 3, -1, -1])
    # correct: index 0; predicted 3; FN: index 2 (unmatched, has GT) -> P = 1/3, R = 1/2
    p, r = match_precision_recall(matches0, gt0)
    assert p == pytest.approx(1 / 3) and r == pytest.approx(0.5)
    p, r = match_precision_recall(np.array([-1, -1]), np.array([-1, -1]))
    assert math.isnan(p) and math.isnan(r)

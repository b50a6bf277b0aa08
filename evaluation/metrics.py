"""Homography-estimation metrics of the evaluation protocol (reference §5.1, SPEC "Evaluation").

* corner error: mean L2 distance between the image corners (0,0), (W,0), (W,H), (0,H) warped by
  the estimated and by the true homography; a missing estimate is a failure (inf);
* AUC@t: area under the cumulative error curve up to t, divided by t, in percent (SuperGlue's
  `pose_auc` formula: sorted errors, recall k/n, the point (0, 0) prepended, the curve cut at t
  with the point (t, last recall) appended, trapezoidal rule);
* two conventions for failures: counted as infinite error (ours, the default) or dropped from
  the list before the AUC (the reference's eval_homography, labelled as such);
* match counts: AMN (mean over pairs) and the reference's per-pair precision / recall;
* how sure a difference is: the AUC difference of two methods on the same pairs with a paired
  bootstrap interval (resampling the pairs), since a set of 50-100 pairs leaves AUC@5
  differences of several points within chance.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from datasets.homographies import image_corners, warp_points

AUC_THRESHOLDS = (5, 10, 25)


# numpy 2 renamed trapz to trapezoid (the GPU machines run numpy 2; this project pins numpy<2).
_trapezoid = getattr(np, "trapezoid", None) or np.trapz

def corner_error(H_est: np.ndarray | None, H_true: np.ndarray, width: float, height: float) -> float:
    """Mean distance (px) between the 4 image corners warped by H_est and by H_true.

    Args:
        H_est: (3, 3) estimate, or None when estimation failed.
        H_true: (3, 3) true homography image 0 → image 1.
        width, height: size of image 0 in the pixels both homographies use.
    Returns:
        the error; inf when H_est is None or gives non-finite corners.
    """
    if H_est is None:
        return float("inf")
    corners = image_corners(width, height)
    diff = warp_points(H_est, corners) - warp_points(H_true, corners)
    err = float(np.linalg.norm(diff, axis=1).mean())
    return err if np.isfinite(err) else float("inf")


def pose_auc(errors: Sequence[float], thresholds: Sequence[float] = AUC_THRESHOLDS) -> list[float]:
    """AUC of the cumulative error curve at each threshold, in percent.

    Args:
        errors: (n,) per-pair errors; inf or nan means failure (it lowers the recall).
    Returns:
        one value per threshold in [0, 100]; nan for each when errors is empty.
    """
    errors = np.asarray(errors, dtype=np.float64).reshape(-1)
    if errors.size == 0:
        return [float("nan")] * len(thresholds)
    errors = np.sort(np.where(np.isnan(errors), np.inf, errors))
    recall = np.arange(1, errors.size + 1) / errors.size
    errors = np.concatenate([[0.0], errors])
    recall = np.concatenate([[0.0], recall])
    aucs = []
    for t in thresholds:
        last = int(np.searchsorted(errors, t))   # errors[:last] < t
        e = np.concatenate([errors[:last], [t]])
        r = np.concatenate([recall[:last], [recall[last - 1]]])
        aucs.append(float(_trapezoid(r, x=e) / t * 100.0))
    return aucs


def homography_auc(errors: Sequence[float], drop_failures: bool,
                   thresholds: Sequence[float] = AUC_THRESHOLDS) -> list[float]:
    """pose_auc with failures (non-finite errors) counted as inf, or dropped (the reference)."""
    errors = np.asarray(errors, dtype=np.float64).reshape(-1)
    if drop_failures:
        errors = errors[np.isfinite(errors)]
    return pose_auc(errors, thresholds)


@dataclass
class AUCTable:
    """AUC in percent under both failure conventions, plus the pair counts."""

    thresholds: tuple[float, ...]
    failures_as_inf: list[float]     # every pair counts; failed pairs have infinite error
    failures_dropped: list[float]    # the reference's convention: failed pairs removed
    n_pairs: int
    n_failed: int

    def format(self) -> str:
        """Two labelled text rows, e.g. for a results file."""
        head = " / ".join(f"@{t:g}" for t in self.thresholds)
        row = lambda v: " / ".join(f"{x:.2f}" for x in v)  # noqa: E731
        return (f"AUC {head} (failures as inf, {self.n_pairs} pairs): {row(self.failures_as_inf)}\n"
                f"AUC {head} (failures dropped [reference], {self.n_pairs - self.n_failed} pairs): "
                f"{row(self.failures_dropped)}")


def auc_table(errors: Sequence[float], thresholds: Sequence[float] = AUC_THRESHOLDS) -> AUCTable:
    """AUC under both conventions for one list of per-pair errors (inf/nan = failure)."""
    errors = np.asarray(errors, dtype=np.float64).reshape(-1)
    return AUCTable(thresholds=tuple(thresholds),
                    failures_as_inf=homography_auc(errors, False, thresholds),
                    failures_dropped=homography_auc(errors, True, thresholds),
                    n_pairs=int(errors.size), n_failed=int((~np.isfinite(errors)).sum()))


@dataclass(frozen=True)
class AUCDifference:
    """AUC@threshold of method b minus method a on the same pairs, and its bootstrap interval."""

    threshold: float
    difference: float
    low: float          # 2.5th percentile of the resampled differences
    high: float         # 97.5th percentile
    n_pairs: int
    samples: int = 0    # bootstrap resamples behind low / high


def paired_auc_difference(errors_a: Sequence[float], errors_b: Sequence[float], threshold: float,
                          samples: int = 2000, seed: int = 0) -> AUCDifference:
    """AUC(b) - AUC(a) with a 95 % paired-bootstrap interval.

    Args:
        errors_a, errors_b: (n,) per-pair errors of two methods on the same n pairs, in the
            same order (inf/nan = failure, counted as infinite error); or (S, n), the same
            pairs' errors under S RANSAC seeds, whose AUC is the mean of the S rows' AUCs.
        samples: bootstrap resamples; each draws n pair indices with replacement and scores
            both methods on the same draw, so what the pairs share (their difficulty) cancels.
    """
    a = np.atleast_2d(np.asarray(errors_a, dtype=np.float64))
    b = np.atleast_2d(np.asarray(errors_b, dtype=np.float64))
    if a.shape != b.shape:
        raise ValueError(f"paired errors need the same pairs: {a.shape} vs {b.shape}")
    n = a.shape[1]
    if n == 0:
        nan = float("nan")
        return AUCDifference(threshold, nan, nan, nan, 0, 0)

    def auc(errors: np.ndarray) -> float:
        return float(np.mean([pose_auc(row, (threshold,))[0] for row in errors]))

    diff = auc(b) - auc(a)
    rng = np.random.default_rng(seed)
    draws = np.empty(samples)
    for k in range(samples):
        i = rng.integers(0, n, n)
        draws[k] = auc(b[:, i]) - auc(a[:, i])
    low, high = np.percentile(draws, [2.5, 97.5])
    return AUCDifference(threshold, float(diff), float(low), float(high), int(n), samples)


def average_match_number(counts: Sequence[int]) -> float:
    """AMN: mean of per-pair match counts over every pair; nan if empty. The harness passes
    RANSAC inliers, as the reference's results.txt lists them: 0 for a pair without a
    homography, and a pair that fails the protocol by having fewer than --min_matches matches
    keeps its few inliers (reference-implementation.md, the AMN row)."""
    counts = np.asarray(counts, dtype=np.float64).reshape(-1)
    return float(counts.mean()) if counts.size else float("nan")


def match_precision_recall(matches0: np.ndarray, gt0: np.ndarray) -> tuple[float, float]:
    """The reference's per-pair precision and recall of predicted matches.

    precision = #correct / #predicted; recall = #correct / (#correct + #FN), where correct means
    the predicted partner equals the GT partner and FN are keypoints predicted unmatched that
    have a GT partner (reference §5.1, item 11).

    Args:
        matches0: (N,) predicted partner in image 1 or -1.
        gt0: (N,) ground-truth partner or -1.
    Returns:
        (precision, recall) as fractions; nan where the denominator is 0.
    """
    matches0, gt0 = np.asarray(matches0), np.asarray(gt0)
    predicted = matches0 >= 0
    correct = int((predicted & (matches0 == gt0)).sum())
    false_neg = int((~predicted & (gt0 >= 0)).sum())
    n_pred = int(predicted.sum())
    precision = correct / n_pred if n_pred else float("nan")
    recall = correct / (correct + false_neg) if correct + false_neg else float("nan")
    return precision, recall

"""Is one evaluation better than another on the same pairs? Paired intervals from two runs.

    python benchmarks/compare_evaluations.py outputs/val_start outputs/val_bin --methods dgims gims

Reads ``per_pair.csv`` of two ``evaluate.py`` output folders (e.g. the same set scored with two
weight folders), keeps the pairs both scored for a method, and prints B minus A for AUC@5/10/25
(failures = infinite error, as the report) and for the mean GT-correct matches, each with a 95 %
paired-bootstrap interval over the pairs (``evaluation.metrics.paired_auc_difference``; the
GT-correct interval resamples the per-pair differences the same way). An interval that holds 0
means the two runs cannot be told apart on these pairs.
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from evaluation.metrics import paired_auc_difference  # noqa: E402

THRESHOLDS = (5.0, 10.0, 25.0)


def read_pairs(folder: Path, method: str) -> dict[str, tuple[float, float]]:
    """{pair: (corner error or inf when failed, GT-correct)} of one method; error rows skipped."""
    rows = {}
    with open(folder / "per_pair.csv", newline="") as f:
        for row in csv.DictReader(f):
            if row["method"] != method or row["error"]:
                continue
            failed = row["failed"] == "True" or row["corner_error"] in ("", "nan", "inf")
            error = float("inf") if failed else float(row["corner_error"])
            rows[row["pair"]] = (error, float(row["correct"]))
    return rows


def compare(a: dict, b: dict, samples: int = 2000, seed: int = 0) -> dict:
    """B minus A on the pairs both hold: {'pairs', 'auc': [AUCDifference...], 'correct':
    (difference, low, high)}."""
    pairs = sorted(set(a) & set(b))
    err_a = [a[p][0] for p in pairs]
    err_b = [b[p][0] for p in pairs]
    aucs = [paired_auc_difference(err_a, err_b, t, samples, seed) for t in THRESHOLDS]
    diff = np.array([b[p][1] - a[p][1] for p in pairs], dtype=np.float64)
    if diff.size == 0:
        return {"pairs": 0, "auc": aucs, "correct": (float("nan"),) * 3}
    rng = np.random.default_rng(seed)
    means = [diff[rng.integers(0, diff.size, diff.size)].mean() for _ in range(samples)]
    low, high = np.percentile(means, [2.5, 97.5])
    return {"pairs": len(pairs), "auc": aucs, "correct": (float(diff.mean()), low, high)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("a", type=Path, help="evaluate.py output folder A (the baseline)")
    p.add_argument("b", type=Path, help="evaluate.py output folder B")
    p.add_argument("--methods", nargs="+", default=["ssn", "scn", "dgims", "gims"])
    p.add_argument("--samples", type=int, default=2000)
    args = p.parse_args(argv)
    for folder in (args.a, args.b):
        if not (folder / "per_pair.csv").is_file():
            print(f"error: no per_pair.csv in {folder}", file=sys.stderr)
            return 2
    print(f"B = {args.b}  minus  A = {args.a}  (95 % paired-bootstrap intervals, "
          f"{args.samples} resamples)")
    for method in args.methods:
        a, b = read_pairs(args.a, method), read_pairs(args.b, method)
        if not (a and b):
            print(f"{method}: not in both runs")
            continue
        out = compare(a, b, args.samples)
        cells = [f"AUC@{d.threshold:g} {d.difference:+.2f} [{d.low:+.2f}, {d.high:+.2f}]"
                 for d in out["auc"]]
        c = out["correct"]
        print(f"{method} ({out['pairs']} pairs): " + "  ".join(cells) +
              f"  GT-correct {c[0]:+.1f} [{c[1]:+.1f}, {c[2]:+.1f}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""How much of an evaluation is RANSAC's luck? The same pairs evaluated under several seeds.

    for s in 0 1 2 3; do python evaluate.py --set heldout --data_root ../shared/data/train-photos \
        --num_pairs 100 --max_keypoints 2048 --ransac_seed $s --output outputs/h2048_rseed$s; done
    python benchmarks/ransac_seed_spread.py outputs/h2048_rseed0 outputs/h2048_rseed1 \
        outputs/h2048_rseed2 outputs/h2048_rseed3

Each folder is one ``evaluate.py`` run of the same pairs and methods under another
``--ransac_seed`` (OpenCV's RANSAC fits the same matches in another order; seed 0 is the
protocol). For every method the script prints its AUC@5/10/25 under each seed, their mean and
standard deviation; then each method minus ``--baseline`` (ssn) under each seed and averaged
over the seeds, with a 95 % paired-bootstrap interval that resamples the pairs alike under every
seed (``evaluation.metrics.paired_auc_difference`` on the (seeds, pairs) errors). GT-correct
matches do not depend on RANSAC and are printed once.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.compare_evaluations import (METHODS, check_same_warps,  # noqa: E402
                                             read_pairs)
from evaluation.metrics import paired_auc_difference, pose_auc  # noqa: E402
from matching.cli import OneLineErrorParser, at_least, check_ranges  # noqa: E402

THRESHOLDS = (5.0, 10.0, 25.0)


def seed_errors(folders: list[Path], method: str) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(pairs every folder scored, (seeds, pairs) corner errors with inf for failures,
    (pairs,) GT-correct of the first folder); ValueError (one line) for a bad per_pair.csv."""
    runs = [read_pairs(f, method) for f in folders]
    pairs = sorted(set.intersection(*(set(r) for r in runs))) if runs else []
    errors = np.array([[run[p][0] for p in pairs] for run in runs], dtype=np.float64)
    correct = np.array([runs[0][p][1] for p in pairs], dtype=np.float64)
    return pairs, errors.reshape(len(runs), len(pairs)), correct


def parse_args(argv=None):
    p = OneLineErrorParser(description=__doc__.split("\n")[0])
    p.add_argument("folders", nargs="+", type=Path,
                   help="evaluate.py output folders of the same pairs, one per RANSAC seed")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    p.add_argument("--baseline", choices=METHODS, default="ssn")
    p.add_argument("--samples", type=int, default=2000)
    args = p.parse_args(argv)
    if args.baseline not in args.methods:
        p.error(f"--baseline {args.baseline} is not one of --methods")
    check_ranges(p, args, {"samples": at_least(1)})   # 0 resamples leave no interval
    return args


def read_runs(folders: list[Path], methods: list[str]) -> dict:
    """{method: seed_errors(...)} of the methods every folder scored a pair of; ValueError
    (one line) for a bad per_pair.csv or folders whose pairs of one name are warped
    differently (another warp --seed, not another RANSAC seed)."""
    for folder in folders[1:]:
        check_same_warps(folders[0], folder)
    data = {m: seed_errors(folders, m) for m in methods}
    return {m: d for m, d in data.items() if d[0]}


def main(argv=None) -> int:
    args = parse_args(argv)
    missing = [str(f) for f in args.folders if not (f / "per_pair.csv").is_file()]
    if missing:
        print(f"error: no per_pair.csv in {', '.join(missing)}", file=sys.stderr)
        return 2
    try:
        data = read_runs(args.folders, args.methods)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.baseline not in data:
        print(f"error: the baseline {args.baseline} is not in every folder", file=sys.stderr)
        return 2
    print(f"{len(args.folders)} RANSAC seeds: " + ", ".join(str(f) for f in args.folders))
    for method, (pairs, errors, correct) in data.items():
        per_seed = np.array([pose_auc(row, THRESHOLDS) for row in errors])   # (seeds, 3)
        spread = per_seed.std(axis=0, ddof=1) if len(per_seed) > 1 else np.zeros(3)
        cells = [f"AUC@{t:g} " + " / ".join(f"{v:.2f}" for v in per_seed[:, i])
                 + f" (mean {per_seed[:, i].mean():.2f} ± {spread[i]:.2f})"
                 for i, t in enumerate(THRESHOLDS)]
        print(f"{method} ({len(pairs)} pairs, GT-correct {correct.mean():.1f}): "
              + "; ".join(cells))
    base_pairs, base_errors, _ = data[args.baseline]
    for method, (pairs, errors, _) in data.items():
        if method == args.baseline:
            continue
        common = sorted(set(pairs) & set(base_pairs))
        a = base_errors[:, [base_pairs.index(q) for q in common]]
        b = errors[:, [pairs.index(q) for q in common]]
        single = [pose_auc(b[s], (5.0,))[0] - pose_auc(a[s], (5.0,))[0] for s in range(len(a))]
        mean = paired_auc_difference(a, b, 5.0, samples=args.samples)
        print(f"{method} − {args.baseline}, AUC@5 by seed: "
              + " / ".join(f"{d:+.2f}" for d in single)
              + f"; mean {mean.difference:+.2f} [{mean.low:+.2f}, {mean.high:+.2f}] "
              f"({len(common)} pairs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Would a dustbin that grows with SIFT keypoint size lift the untrained matcher's AUC?

    python benchmarks/size_dustbin.py --cache outputs/valcache \
        --pairs outputs/valcache/predictions/scn/KEY  A:S0 [A:S0 ...] [--threshold 0.02]

The untrained descriptor-preserving start (models/matcher_init.py, what ships) is exactly
log-Sinkhorn over (s^2/8) cos(d_i, d_j) with one dustbin score of 1 (tests/test_matcher_init.py),
for every graph, since no message crosses an edge. So its predictions can be recomputed from the
cached CAR-HyNet descriptors alone, and with a dustbin score per keypoint instead:

    bin_i = 1 + A * max(0, log2(size_i / S0))      (size_i: SIFT size (diameter, px))

A = 0 is the start itself (D-GIMS, every keypoint kept). Each A:S0 is run through the protocol
(mutual best, threshold, RANSAC 3 px, corner error), and printed with its AUC@5 minus the
start's, with the 95 % paired-bootstrap interval over the pairs.

Why: the 1-3 px inliers that cost RANSAC's final fit AUC are mostly the large keypoints
(benchmarks/precision_by_scale.py). A matcher that knew a keypoint's size could send the large
ones to the dustbin more readily; this measures the most such a cue is worth before training
one to use it.

``--cache`` is the evaluation's ``--cache_dir`` (its features hold SIFT sizes and the CAR-HyNet
descriptors); ``--pairs`` is any cached prediction folder of those pairs (it gives the keypoints,
their order and the true homography). Only the descriptors of ``--carhynet_weights`` are read:
a cache holds one entry per image for every CAR-HyNet evaluated on it, and each entry says
which network made it (evaluation/cache.py).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from cached_pairs import (SHARED, carhynet_index, map_pairs, pair_features,  # noqa: E402
                          protocol_score, start_matches)
from evaluation.harness import weight_file_fingerprint  # noqa: E402
from evaluation.metrics import paired_auc_difference, pose_auc  # noqa: E402
from matching.cli import OneLineErrorParser, check_ranges, up_to_cores  # noqa: E402
from models.weights import WeightsNotFoundError  # noqa: E402

# Sinkhorn match probabilities lie in [0, 1]: a threshold of 1 or more keeps no match.
RANGES = {"threshold": (lambda v: 0 <= v < 1, "in [0, 1)"),
          "workers": up_to_cores()}


def size_bins(size: np.ndarray, a: float, s0: float):
    """(N,) dustbin score per keypoint: 1 below S0 px, rising by A per doubling above."""
    import torch
    return torch.from_numpy(1.0 + a * np.maximum(np.log2(size / s0), 0.0)).float()


def predict(z: dict, features, a: float, s0: float, threshold: float) -> tuple[float, int]:
    """Corner error and GT-correct count of the start with size dustbins on one cached pair."""
    (size0, d0), (size1, d1) = features
    matches = start_matches(d0, d1, size_bins(size0, a, s0), size_bins(size1, a, s0), threshold)
    return protocol_score(z, matches)


def _pair(job):
    import torch
    torch.set_num_threads(1)
    path, settings, threshold = job
    z, features = pair_features(path, SHARED["index"])
    return [predict(z, features, a, s0, threshold) for a, s0 in settings]


def parse_setting(text: str) -> tuple[float, float]:
    try:
        a, s0 = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"want A:S0 (e.g. 20:8), got {text!r}") from None
    if not (0 <= a < math.inf and 0 < s0 < math.inf):     # NaN fails both too
        raise argparse.ArgumentTypeError(f"want finite A >= 0 and S0 > 0, got {text!r}")
    return a, s0


def main(argv=None) -> int:
    p = OneLineErrorParser(description=__doc__.split("\n")[0])
    p.add_argument("--cache", required=True, type=Path, help="the evaluation's --cache_dir")
    p.add_argument("--pairs", required=True, type=Path, help="a cached prediction folder")
    p.add_argument("--carhynet_weights", default="weights", type=Path,
                   help="weights folder of the CAR-HyNet whose cached descriptors to read")
    p.add_argument("--threshold", type=float, default=0.02, help="match threshold")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("settings", nargs="+", type=parse_setting, metavar="A:S0")
    args = p.parse_args(argv)
    check_ranges(p, args, RANGES)
    files = sorted(args.pairs.glob("*.npz"))
    try:
        fingerprint = weight_file_fingerprint("carhynet", args.carhynet_weights)
    except WeightsNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    index = carhynet_index(args.cache, fingerprint)
    if not files or not index:
        print(f"error: no {'prediction files' if not files else 'CAR-HyNet features'} "
              f"in {args.pairs if not files else args.cache}"
              f"{'' if not files else ' made by ' + str(args.carhynet_weights)}", file=sys.stderr)
        return 2
    settings = [(0.0, 1.0), *args.settings]          # the start first: the baseline
    jobs = [(f, settings, args.threshold) for f in files]
    try:
        results = map_pairs(_pair, jobs, args.workers, {"index": index})
    except KeyError as exc:
        print(f"error: {exc.args[0]}", file=sys.stderr)
        return 2
    errors = np.array([[r[0] for r in pair] for pair in results])     # (pairs, settings)
    correct = np.array([[r[1] for r in pair] for pair in results])
    print(f"{len(files)} pairs, threshold {args.threshold:g}")
    print("| A | S0 (px) | AUC@5 | minus the start (95 % interval) | GT-correct |")
    print("|---|---|---|---|---|")
    for k, (a, s0) in enumerate(settings):
        d = paired_auc_difference(errors[:, 0], errors[:, k], 5.0)
        label, edge = ("start", "-") if k == 0 else (f"{a:g}", f"{s0:g}")
        print(f"| {label} | {edge} | {pose_auc(errors[:, k], (5,))[0]:.2f} | "
              f"{d.difference:+.2f} [{d.low:+.2f}, {d.high:+.2f}] | {correct[:, k].mean():.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

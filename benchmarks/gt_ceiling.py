"""What can any matcher reach on these SIFT keypoints? The GT-correct ceiling and an oracle AUC.

    python benchmarks/gt_ceiling.py --data ../shared/data/train-photos --num_pairs 100 \
        --keypoints 1024 2048 --radii 1 2 3

For each held-out pair of `evaluate.py --set heldout` (same images, TEST-preset homographies,
seed 0, 800x600), SIFT keypoints are detected as every method detects them. A keypoint pair
(i, j) is a true correspondence within r px when |H x_i - x_j| < r. Printed per budget and r:

* ceiling: the largest one-to-one set of true correspondences (maximum bipartite matching),
  the most GT-correct matches (evaluate.py counts within 3 px) a one-to-one matcher can output;
* oracle AUC@5/10/25: that set given to the evaluation's RANSAC (3 px) and scored by the
  evaluation's corner error, i.e. a matcher that outputs exactly the true correspondences and
  nothing else. It measures how precise the keypoints themselves are, not a matcher.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from scipy.sparse import csr_matrix  # noqa: E402
from scipy.sparse.csgraph import maximum_bipartite_matching  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from matching.cli import OneLineErrorParser, at_least, check_ranges, report_errors  # noqa: E402

RANGES = {"num_pairs": at_least(1)}
LIST_RANGES = {"keypoints": at_least(0),                  # 0: every keypoint SIFT finds
               "radii": (lambda v: 0 < v < math.inf, "> 0 and finite")}


def true_correspondences(xy0: np.ndarray, xy1: np.ndarray, H: np.ndarray,
                         radius: float) -> np.ndarray:
    """(K, 2) index pairs: the largest one-to-one set with |H xy0[i] - xy1[j]| < radius."""
    if len(xy0) == 0 or len(xy1) == 0:
        return np.zeros((0, 2), np.int64)
    proj = cv2.perspectiveTransform(xy0.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)
    near = cKDTree(xy1).query_ball_point(proj, radius - 1e-9)
    rows = np.array([i for i, js in enumerate(near) for _ in js], np.int64)
    cols = np.array([j for js in near for j in js], np.int64)
    graph = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(xy0), len(xy1)))
    partner = maximum_bipartite_matching(graph, perm_type="column")
    i = np.nonzero(partner >= 0)[0]
    return np.stack([i, partner[i]], axis=1)


def main(argv=None) -> int:
    p = OneLineErrorParser(description=__doc__.split("\n")[0])
    # --data_root too: evaluation.sets names that flag in its messages (as evaluate.py does)
    p.add_argument("--data", "--data_root", dest="data", default="../shared/data/train-photos")
    p.add_argument("--set", default="heldout", choices=("heldout", "val"))
    p.add_argument("--num_pairs", type=int, default=100)
    p.add_argument("--keypoints", type=int, nargs="+", default=[1024, 2048],
                   help="SIFT budgets per image (0: every keypoint)")
    p.add_argument("--radii", type=float, nargs="+", default=[1.0, 2.0, 3.0])
    args = p.parse_args(argv)
    check_ranges(p, args, RANGES, LIST_RANGES)
    return report_errors(lambda: _run(args))


def _run(args) -> int:
    from evaluation.metrics import corner_error, pose_auc
    from evaluation.sets import resolve_set
    from features.sift import create_sift, detect_sift
    from matching.ransac import ransac_homography
    pairs = resolve_set(args.set, args.data, 0, None, args.num_pairs, (800, 600), None).pairs
    sift = create_sift()
    counts = {(k, r): [] for k in args.keypoints for r in args.radii}
    errors = {(k, r): [] for k in args.keypoints for r in args.radii}
    for spec in pairs:
        pair = spec.load()
        h, w = pair.image0.shape[:2]
        for k in args.keypoints:
            xy0 = detect_sift(pair.image0, k, sift).xy
            xy1 = detect_sift(pair.image1, k, sift).xy
            for r in args.radii:
                idx = true_correspondences(xy0, xy1, pair.H, r)
                counts[k, r].append(len(idx))
                fit = ransac_homography(xy0[idx[:, 0]], xy1[idx[:, 1]])
                errors[k, r].append(corner_error(fit.H, pair.H, w, h))
    print(f"{len(pairs)} {args.set} pairs, 800x600")
    print("| keypoints | radius (px) | ceiling: mean one-to-one true correspondences | "
          "oracle AUC@5 | AUC@10 | AUC@25 |")
    print("|---|---|---|---|---|---|")
    for (k, r), c in counts.items():
        auc = pose_auc(errors[k, r], (5, 10, 25))
        print(f"| {k or 'all'} | {r:g} | {np.mean(c):.1f} | " + " | ".join(f"{a:.2f}" for a in auc) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

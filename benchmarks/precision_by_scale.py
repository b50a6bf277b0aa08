"""Which matches are imprecise? RANSAC inliers' true offsets by SIFT keypoint size, from the
predictions and features that ``evaluate.py`` cached.

    python benchmarks/precision_by_scale.py --cache outputs/eval/cache \
        ssn=outputs/eval/cache/predictions/ssn/KEY [scn=... gims=...]

``--cache`` is the evaluation's ``--cache_dir`` (its ``features/`` hold every image's SIFT
keypoints with their sizes); each ``LABEL=FOLDER`` is a folder of per-pair predictions
(``benchmarks/match_offsets.py`` reads the same). A match's size is the larger of its two
keypoints' SIFT sizes (diameters, px). Printed per folder:
- for each size bucket, its share of the inliers and the share of those within 1 px, 1-3 px
  and >= 3 px of the truth;
- AUC@5 of the protocol, and of the protocol's RANSAC run again on the matches smaller than
  each ``--below`` size (no ground truth used: a filter any method could apply).

Why: SIFT localises a keypoint to a fraction of its scale, so the 1-3 px inliers that cost
RANSAC's final fit AUC (weights/README.md) should be the large keypoints. The matcher sees only
positions and scale-normalised descriptors, so it has no input that says which those are.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from evaluation.cache import load_npz  # noqa: E402
from evaluation.metrics import pose_auc  # noqa: E402
from match_offsets import filtered_error, load_prediction, pair_error, pair_offsets  # noqa: E402
from matching.cli import OneLineErrorParser, above, check_ranges, report_errors  # noqa: E402

SIZE_EDGES = (3.0, 5.0, 8.0, 15.0)      # px: buckets [0, 3), [3, 5), [5, 8), [8, 15), [15, inf)
LIST_RANGES = {"below": above(0)}       # a size filter of 0 px or less keeps no match


def cached_features(cache: Path):
    """(key, features) of every readable cached image that has sizes: key is its float32 (N,2)
    positions' bytes (how a prediction's keypoints find their image), features the npz dict."""
    for path in (cache / "features").glob("*/*.npz"):
        z = load_npz(path)
        if z is not None and "xy" in z and "size" in z:
            yield np.asarray(z["xy"], np.float32).tobytes(), z


def size_index(cache: Path) -> dict[bytes, np.ndarray]:
    """Keypoint sizes (N,) of every cached image, keyed by its positions' bytes."""
    return {key: np.asarray(z["size"], np.float64) for key, z in cached_features(cache)}


def match_sizes(z: dict, sizes: dict[bytes, np.ndarray]) -> np.ndarray:
    """(K,) larger SIFT size of each of a prediction's K matches (its keypoints looked up in
    ``sizes``); KeyError when an image's features are not in the cache."""
    found = [sizes.get(np.asarray(z[k], np.float32).tobytes()) for k in ("keypoints0", "keypoints1")]
    if found[0] is None or found[1] is None:
        raise KeyError("a prediction's keypoints are not in the feature cache")
    rows = np.flatnonzero(z["matches"] >= 0)
    return np.maximum(found[0][rows], found[1][z["matches"][rows]])


def check_matches(path: Path, z: dict) -> None:
    """ValueError (one line naming the file) unless matches and inliers have one entry per
    image-0 keypoint and every match is -1 or an image-1 keypoint."""
    matches, n0, n1 = z["matches"], len(z["keypoints0"]), len(z["keypoints1"])
    if matches.shape != (n0,) or z["inliers"].shape != (n0,):
        raise ValueError(f"{path}: matches {matches.shape} and inliers {z['inliers'].shape} "
                         f"for {n0} image-0 keypoints")
    bad = matches[(matches < -1) | (matches >= n1)]
    if len(bad):
        raise ValueError(f"{path}: match index {bad[0]} out of range for {n1} image-1 keypoints")


def summarize(folder: Path, sizes: dict[bytes, np.ndarray], below: list[float]) -> dict:
    """Inlier offset shares per size bucket and the size-filtered AUC@5 of one folder."""
    files = sorted(folder.glob("*.npz"))
    if not files:
        raise FileNotFoundError(f"{folder}: no prediction files (*.npz)")
    offsets, size_of, errors = [], [], {"protocol": [], **{b: [] for b in below}}
    for path in files:
        z = load_prediction(path)
        check_matches(path, z)
        try:
            s = match_sizes(z, sizes)
        except KeyError as exc:
            raise FileNotFoundError(f"{path}: {exc.args[0]}") from None
        o, inlier = pair_offsets(z)
        offsets.append(o[inlier])
        size_of.append(s[inlier])
        errors["protocol"].append(pair_error(z))
        for b in below:
            errors[b].append(filtered_error(z, s < b))
    offsets, size_of = np.concatenate(offsets), np.concatenate(size_of)
    bucket = np.searchsorted(np.asarray(SIZE_EDGES), size_of, side="right")
    table = []
    for b in range(len(SIZE_EDGES) + 1):
        o = offsets[bucket == b]
        n = max(len(o), 1)
        table.append((len(o) / max(len(offsets), 1), (o < 1).sum() / n,
                      ((o >= 1) & (o < 3)).sum() / n, (o >= 3).sum() / n))
    return {"pairs": len(files), "buckets": table,
            "auc5": {k: pose_auc(v, (5,))[0] for k, v in errors.items()}}


def main(argv=None) -> int:
    p = OneLineErrorParser(description=__doc__.split("\n")[0])
    p.add_argument("--cache", required=True, type=Path, help="the evaluation's --cache_dir")
    p.add_argument("--below", type=float, nargs="+", default=[8.0, 12.0, 16.0, 24.0],
                   metavar="PX", help="size filters for the AUC columns")
    p.add_argument("folders", nargs="+", metavar="[LABEL=]FOLDER")
    args = p.parse_args(argv)
    check_ranges(p, args, {}, LIST_RANGES)
    return report_errors(lambda: _run(args))


def _run(args) -> int:
    sizes = size_index(args.cache)
    if not sizes:
        print(f"error: {args.cache}/features: no cached features", file=sys.stderr)
        return 2
    rows = []
    for item in args.folders:       # every folder read before anything is printed
        label, _, path = item.rpartition("=")
        rows.append((label or Path(path).name, summarize(Path(path), sizes, args.below)))
    edges = (0.0, *SIZE_EDGES, float("inf"))
    print("| method | size (px) | share of inliers | < 1 px | 1-3 px | >= 3 px |")
    print("|---|---|---|---|---|---|")
    for label, s in rows:
        for b, shares in enumerate(s["buckets"]):
            print(f"| {label} | {edges[b]:g}-{edges[b + 1]:g} | "
                  + " | ".join(f"{100 * x:.1f} %" for x in shares) + " |")
    print()
    print("| method | pairs | AUC@5 | " + " | ".join(f"AUC@5, sizes < {b:g} px" for b in args.below)
          + " |")
    print("|---" * (3 + len(args.below)) + "|")
    for label, s in rows:
        a = s["auc5"]
        print(f"| {label} | {s['pairs']} | {a['protocol']:.2f} | "
              + " | ".join(f"{a[b]:.2f}" for b in args.below) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

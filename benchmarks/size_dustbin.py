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
import sys
from multiprocessing import Pool
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from evaluation.cache import load_npz  # noqa: E402
from evaluation.harness import weight_file_fingerprint  # noqa: E402
from evaluation.metrics import paired_auc_difference, pose_auc  # noqa: E402
from match_offsets import matched_points, pair_error, pair_offsets  # noqa: E402
from models.weights import WeightsNotFoundError  # noqa: E402
from precision_by_scale import cached_features  # noqa: E402

SCALE = 10.0          # the start's s (models/matcher_init.py): scores (s^2 / 8) cos
ITERATIONS = 20       # the matcher's Sinkhorn iterations in evaluation


def carhynet_index(cache: Path, fingerprint: str) -> dict[bytes, tuple[np.ndarray, np.ndarray]]:
    """(sizes (N,), CAR-HyNet descriptors (N,128)) of every image the CAR-HyNet of this
    fingerprint described, keyed by its float32 (N,2) positions' bytes. Entries of other
    networks, and of SIFT, are left out by their stamp."""
    return {key: (np.asarray(z["size"], np.float64), np.asarray(z["descriptors"], np.float32))
            for key, z in cached_features(cache) if str(z.get("carhynet", "")) == fingerprint}


def size_bins(size: np.ndarray, a: float, s0: float):
    """(N,) dustbin score per keypoint: 1 below S0 px, rising by A per doubling above."""
    import torch
    return torch.from_numpy(1.0 + a * np.maximum(np.log2(size / s0), 0.0)).float()


def predict(z: dict, features, a: float, s0: float, threshold: float) -> tuple[float, int]:
    """Corner error and GT-correct count of the start with size dustbins on one cached pair."""
    import torch
    from models.sinkhorn import extract_matches, sinkhorn_log
    (size0, d0), (size1, d1) = features
    n, m = len(d0), len(d1)
    couplings = torch.empty(n + 1, m + 1)
    couplings[:n, :m] = (SCALE ** 2 / 8) * (torch.from_numpy(d0) @ torch.from_numpy(d1).t())
    couplings[:n, m] = size_bins(size0, a, s0)
    couplings[n, :m] = size_bins(size1, a, s0)
    couplings[n, m] = 1.0
    matches = extract_matches(sinkhorn_log(couplings, ITERATIONS), threshold)["matches0"].numpy()
    return protocol_score(z, matches)


def protocol_score(z: dict, matches: np.ndarray) -> tuple[float, int]:
    """Corner error and GT-correct count of matches (N,) (index into image 1, or -1) of the
    cached pair z, through the evaluation's RANSAC (3 px, seeded)."""
    from matching.ransac import ransac_homography
    scored = dict(z, matches=matches, inliers=np.zeros(len(matches), bool))
    p0, p1, _ = matched_points(scored)
    H = ransac_homography(p0, p1).H
    scored["homography"] = H if H is not None else np.full((3, 3), np.nan)
    offsets, _ = pair_offsets(scored)
    return pair_error(scored), int((offsets < 3).sum())


def pair_features(path: Path, index: dict) -> tuple[dict, list]:
    """(cached pair, [(sizes, descriptors) of image 0, of image 1]) from ``carhynet_index``;
    KeyError when its images are not in the index."""
    z = load_npz(path)
    features = [index.get(np.asarray(z[k], np.float32).tobytes()) for k in ("keypoints0", "keypoints1")]
    if features[0] is None or features[1] is None:
        raise KeyError(f"{path.name}: these weights' CAR-HyNet features of the pair are not in "
                       "the cache (run evaluate.py with them and this --cache_dir first)")
    return z, features


def _pair(job):
    import torch
    torch.set_num_threads(1)
    path, settings, threshold = job
    z, features = pair_features(path, SHARED["index"])
    return [predict(z, features, a, s0, threshold) for a, s0 in settings]


SHARED: dict = {}        # what every job of map_pairs reads (the descriptor index), per process


def _share(data: dict) -> None:
    SHARED.clear()
    SHARED.update(data)


def map_pairs(worker, jobs: list, workers: int, shared: dict) -> list:
    """[worker(job) for job in jobs], in ``workers`` processes (1: this one). ``shared`` (read
    as SHARED) goes to each process once, not pickled again with every job: the index of 200
    images at 2,048 keypoints is 200 MB."""
    if workers <= 1:
        _share(shared)
        try:
            return [worker(job) for job in jobs]
        finally:
            SHARED.clear()       # the index is not kept alive by this module after the run
    with Pool(workers, initializer=_share, initargs=(shared,)) as pool:
        return pool.map(worker, jobs, chunksize=4)


def parse_setting(text: str) -> tuple[float, float]:
    try:
        a, s0 = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"want A:S0 (e.g. 20:8), got {text!r}") from None
    if a < 0 or s0 <= 0:
        raise argparse.ArgumentTypeError(f"want A >= 0 and S0 > 0, got {text!r}")
    return a, s0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cache", required=True, type=Path, help="the evaluation's --cache_dir")
    p.add_argument("--pairs", required=True, type=Path, help="a cached prediction folder")
    p.add_argument("--carhynet_weights", default="weights", type=Path,
                   help="weights folder of the CAR-HyNet whose cached descriptors to read")
    p.add_argument("--threshold", type=float, default=0.02, help="match threshold")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("settings", nargs="+", type=parse_setting, metavar="A:S0")
    args = p.parse_args(argv)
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

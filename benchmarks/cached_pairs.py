"""What the cached-pair probes share: the cached CAR-HyNet descriptors, the untrained start's
matches recomputed from them, the evaluation's score of a match set, and a process pool.

Used by ``size_dustbin.py`` and ``descriptor_whitening.py``. Both read the evaluation's
``--cache_dir`` (features of every image, stamped with the network that made them) and one
cached prediction folder of the pairs (keypoints, their order, the true homography).

The untrained descriptor-preserving start (models/matcher_init.py, what ships) is exactly
log-Sinkhorn over (s^2/8) cos(d_i, d_j) with a dustbin score of 1 (tests/test_matcher_init.py)
for every graph, since no message crosses an edge. ``start_matches`` computes it from the
descriptors alone, with any dustbin score per keypoint.
"""
from __future__ import annotations

import sys
from multiprocessing import Pool
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from match_offsets import load_prediction, matched_points, pair_error, pair_offsets  # noqa: E402
from precision_by_scale import cached_features  # noqa: E402

SCALE = 10.0          # the start's s (models/matcher_init.py): scores (s^2 / 8) cos
ITERATIONS = 20       # the matcher's Sinkhorn iterations in evaluation


def carhynet_index(cache: Path, fingerprint: str) -> dict[bytes, tuple[np.ndarray, np.ndarray]]:
    """(sizes (N,), CAR-HyNet descriptors (N,128)) of every image the CAR-HyNet of this
    fingerprint described, keyed by its float32 (N,2) positions' bytes. Entries of other
    networks, and of SIFT, are left out by their stamp."""
    return {key: (np.asarray(z["size"], np.float64), np.asarray(z["descriptors"], np.float32))
            for key, z in cached_features(cache) if str(z.get("carhynet", "")) == fingerprint}


def pair_features(path: Path, index: dict) -> tuple[dict, list]:
    """(cached pair, [(sizes, descriptors) of image 0, of image 1]) from ``carhynet_index``;
    KeyError (the callers' one-line error) when it is unreadable or not a prediction, or when
    its images are not in the index."""
    try:
        z = load_prediction(path, ("keypoints0", "keypoints1"))
    except ValueError:
        raise KeyError(f"{path}: unreadable or not a cached prediction") from None
    features = [index.get(np.asarray(z[k], np.float32).tobytes()) for k in ("keypoints0", "keypoints1")]
    if features[0] is None or features[1] is None:
        raise KeyError(f"{path.name}: these weights' CAR-HyNet features of the pair are not in "
                       "the cache (run evaluate.py with them and this --cache_dir first)")
    return z, features


def start_matches(d0: np.ndarray, d1: np.ndarray, bins0, bins1, threshold: float) -> np.ndarray:
    """(N,) matches of the untrained start (index into image 1, or -1) for descriptors d0
    (N,128), d1 (M,128) and dustbin scores bins0 (N,), bins1 (M,) (float tensors)."""
    import torch
    from models.sinkhorn import extract_matches, sinkhorn_log
    n, m = len(d0), len(d1)
    couplings = torch.empty(n + 1, m + 1)
    couplings[:n, :m] = (SCALE ** 2 / 8) * (torch.from_numpy(d0) @ torch.from_numpy(d1).t())
    couplings[:n, m] = bins0
    couplings[n, :m] = bins1
    couplings[n, m] = 1.0
    return extract_matches(sinkhorn_log(couplings, ITERATIONS), threshold)["matches0"].numpy()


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

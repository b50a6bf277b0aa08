"""Spatial primitives shared by the fast AGC and its networkx oracle.

Both implementations must make identical choices at exact ties (duplicate SIFT
keypoints, integer pixel positions), so every distance and centroid that decides
something is computed by the one routine here, with the same operands in the same
order. Coordinates are (x, y) pixels, float64.
"""

from __future__ import annotations

from itertools import chain

import numpy as np
from scipy.spatial import cKDTree

# Relative and absolute slack that turns a KD-tree distance into a radius certain to
# contain every point whose own squared distance ties with the minimum: KD-tree and
# sq_dist round differently, by about 1e-16 relative.
_TIE_SLACK = 1e-7

# The most pairs a radius may link. The paper's β = 15 px gives about 73,000 at its 10,000
# keypoints on 800x600 (the reference's training β = 25 about 200,000); a radius near the
# image's size would give all N(N-1)/2 = 50 million, gigabytes in the neighbour search, AGC's
# similarities and the GNN's messages, and the process would be killed for memory instead.
MAX_RADIUS_PAIRS = 5_000_000


def sq_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared Euclidean distance dx·dx + dy·dy, elementwise with broadcasting.

    Args:
        a: (..., 2) points.
        b: (..., 2) points broadcastable against ``a``.

    Returns:
        (...) float64. Symmetric bit for bit (a−b is the exact negative of b−a).
    """
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]


def centroid(points: np.ndarray, members: np.ndarray) -> np.ndarray:
    """Mean position (2,) of ``points[members]``, ``members`` sorted ascending."""
    return np.add.reduce(points[members], axis=0) / members.shape[0]


def candidate_pairs(
    points: np.ndarray, radius: float, tree: cKDTree | None = None
) -> np.ndarray:
    """All pairs i < j with ‖p_i − p_j‖ ≤ radius (Algorithm 1, PairsWithinRadius).

    Args:
        points: (N, 2) float64.
        radius: β in pixels, ≥ 0.
        tree: optional cKDTree of ``points`` (built here if None).

    Returns:
        (C, 2) int64 sorted lexicographically.
    """
    if points.shape[0] < 2:
        return np.zeros((0, 2), dtype=np.int64)
    tree = cKDTree(points) if tree is None else tree
    check_pair_count(tree, radius)
    pairs = tree.query_pairs(r=float(radius), output_type="ndarray")
    pairs = pairs.astype(np.int64).reshape(-1, 2)  # rows (i, j) with i < j
    # One int64 key per pair sorts faster than a two-key lexsort.
    n = points.shape[0]
    keys = np.sort(pairs[:, 0] * n + pairs[:, 1])
    return np.stack([keys // n, keys % n], axis=1)


def check_pair_count(tree: cKDTree, radius: float) -> None:
    """ValueError when more than MAX_RADIUS_PAIRS pairs of the tree's points lie within
    ``radius``; counting them (a few ms at 10,000 points) allocates nothing."""
    n = tree.n
    if n * (n - 1) // 2 <= MAX_RADIUS_PAIRS:
        return
    pairs = (int(tree.count_neighbors(tree, float(radius))) - n) // 2   # less the self-pairs
    if pairs > MAX_RADIUS_PAIRS:
        raise ValueError(f"a radius of {radius:g} px links {pairs:,} pairs of the {n:,} "
                         f"keypoints, more than {MAX_RADIUS_PAIRS:,}: lower it (the paper's "
                         f"beta is 15 px at 800x600) or the number of keypoints")


def flatten_ball_lists(lists: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Turn query_ball_point's lists into (group, index) int64 arrays."""
    lengths = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
    total = int(lengths.sum())
    flat = np.fromiter(chain.from_iterable(lists), dtype=np.int64, count=total)
    group = np.repeat(np.arange(len(lists), dtype=np.int64), lengths)
    return group, flat


def _first_per_group(group: np.ndarray, *keys: np.ndarray) -> np.ndarray:
    """Positions of the lexicographically smallest (keys...) row of each group."""
    order = np.lexsort(tuple(reversed(keys)) + (group,))
    g = group[order]
    first = np.ones(g.shape[0], dtype=bool)
    first[1:] = g[1:] != g[:-1]
    return order[first]


def nearest_other(
    points: np.ndarray,
    queries: np.ndarray,
    tie_key: np.ndarray | None = None,
    tree: cKDTree | None = None,
) -> np.ndarray:
    """Nearest other point of each query point (Eq. for isolated vertices).

    Ties in distance go to the lowest ``tie_key`` (default: the lowest index), so
    the answer matches a brute-force ``argmin`` over ``sq_dist``.

    Args:
        points: (N, 2) float64 with N ≥ 2.
        queries: (Q,) int64 point indices.
        tie_key: optional (N,) int64 distinct keys ranking tied candidates.
        tree: optional cKDTree of ``points`` (built here if None).

    Returns:
        (Q,) int64 indices j ≠ query.
    """
    tree = cKDTree(points) if tree is None else tree
    q_pts = points[queries]
    # k=2: the query itself is at distance 0, so column 1 is the nearest other
    # distance even when duplicates of the query come first.
    dist, _ = tree.query(q_pts, k=2)
    radius = dist[:, 1] * (1.0 + _TIE_SLACK) + _TIE_SLACK
    group, cand = flatten_ball_lists(tree.query_ball_point(q_pts, radius))
    other = cand != queries[group]
    group, cand = group[other], cand[other]
    d2 = sq_dist(points[cand], q_pts[group])
    pick = _first_per_group(group, d2, cand if tie_key is None else tie_key[cand])
    return cand[pick]


def _bbox_filter(pts: np.ndarray, ref: np.ndarray, margin: float) -> np.ndarray:
    """Mask of ``pts`` inside the bounding box of ``ref`` grown by ``margin``."""
    lo = ref.min(axis=0) - margin
    hi = ref.max(axis=0) + margin
    return np.all((pts >= lo) & (pts <= hi), axis=1)


def _candidate_cross_pairs(
    pa: np.ndarray, pb: np.ndarray, dense_limit: int
) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (ia, ib) of positions that may realise the minimum cross distance."""
    if pa.shape[0] * pb.shape[0] <= dense_limit:
        ia, ib = np.indices((pa.shape[0], pb.shape[0]))
        return ia.ravel(), ib.ravel()
    tree = cKDTree(pb)
    dist, _ = tree.query(pa, k=1)
    radius = float(dist.min()) * (1.0 + _TIE_SLACK) + _TIE_SLACK
    return flatten_ball_lists(tree.query_ball_point(pa, radius))


def closest_pair(
    points: np.ndarray,
    set_a: np.ndarray,
    set_b: np.ndarray,
    dense_limit: int = 1 << 12,
) -> tuple[int, int]:
    """Closest vertex pair between two disjoint vertex sets (fine graph construction).

    The pair minimises (squared distance, min index, max index) lexicographically,
    which is exactly what a brute-force search over all pairs returns.

    Args:
        points: (N, 2) float64.
        set_a, set_b: (A,), (B,) int64 non-empty vertex indices.
        dense_limit: largest A'·B' compared exhaustively before using a KD-tree.

    Returns:
        (u, v) with u < v.
    """
    pa, pb = points[set_a], points[set_b]
    if pa.shape[0] * pb.shape[0] > dense_limit:
        # Any cross distance bounds the minimum; points farther than that from the
        # other set's bounding box cannot be part of the closest pair. The distance
        # from one point of the smaller set to the larger set is a tight bound at
        # the cost of one pass over the larger set (merges are often 10⁴ against 10).
        small, large = (pa, pb) if pa.shape[0] <= pb.shape[0] else (pb, pa)
        bound = np.sqrt(sq_dist(large, small[0]).min()) * (1.0 + _TIE_SLACK)
        bound += _TIE_SLACK
        keep_b = _bbox_filter(pb, pa, bound)
        keep_a = _bbox_filter(pa, pb[keep_b], bound)
        set_a, pa = set_a[keep_a], pa[keep_a]
        set_b, pb = set_b[keep_b], pb[keep_b]
    ia, ib = _candidate_cross_pairs(pa, pb, dense_limit)
    d2 = sq_dist(pa[ia], pb[ib])
    tie = d2 == d2.min()
    u, v = set_a[ia[tie]], set_b[ib[tie]]
    lo, hi = np.minimum(u, v), np.maximum(u, v)
    best = np.lexsort((hi, lo))[0]
    return int(lo[best]), int(hi[best])

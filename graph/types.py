"""The graph type every builder in ``graph/`` returns, and input checks shared by them.

Symbols: N keypoints, D descriptor dimension, E undirected edges, K kept vertices.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Graph:
    """An undirected keypoint graph.

    Attributes:
        num_points: N, the number of keypoints the graph was built from.
        kept: (K,) int64, sorted original indices of the vertices that stay in the
            graph. Keypoints not listed were removed (AGC's small-subgraph removal) and
            take no part in matching.
        edges: (E, 2) int64 in original keypoint indices, each row (i, j) with i < j,
            rows unique and sorted lexicographically; both ends are in ``kept``.
        gamma: AGC's similarity threshold γ (Eq. 2); nan for builders without one or
            when there is no pair to take a percentile of.
        builder: name of the construction that produced the graph.
        stats: counts describing the construction (for logs and figures).
    """

    num_points: int
    kept: np.ndarray
    edges: np.ndarray
    gamma: float = float("nan")
    builder: str = ""
    stats: dict = field(default_factory=dict, compare=False)

    @property
    def num_kept(self) -> int:
        """K, the number of vertices left in the graph."""
        return int(self.kept.shape[0])

    @property
    def num_edges(self) -> int:
        """E, the number of undirected edges."""
        return int(self.edges.shape[0])

    @property
    def removed(self) -> np.ndarray:
        """(N − K,) int64 sorted original indices of the removed keypoints."""
        mask = np.ones(self.num_points, dtype=bool)
        mask[self.kept] = False
        return np.flatnonzero(mask).astype(np.int64)

    def local_edges(self) -> np.ndarray:
        """(E, 2) int64 edges re-indexed to positions 0..K−1 within ``kept``.

        ValueError when an edge ends at a vertex that is not kept (a hand-made graph): the
        search would quietly give it the next kept vertex's position."""
        local = np.searchsorted(self.kept, self.edges).astype(np.int64)
        missing = np.append(self.kept, -1)[local] != self.edges   # past the end: no vertex
        if missing.any():
            raise ValueError(f"an edge ends at vertex {int(self.edges[missing][0])}, which is "
                             f"not kept")
        return local

    def same_structure(self, other: "Graph") -> bool:
        """True when N, kept vertices, edges and γ agree (nan equals nan)."""
        same_gamma = self.gamma == other.gamma or (
            np.isnan(self.gamma) and np.isnan(other.gamma)
        )
        return (
            self.num_points == other.num_points
            and np.array_equal(self.kept, other.kept)
            and np.array_equal(self.edges, other.edges)
            and bool(same_gamma)
        )


def canonical_edges(pairs: np.ndarray | list) -> np.ndarray:
    """Return (E, 2) int64 edges with i < j, unique, sorted; self loops are dropped.

    Args:
        pairs: (M, 2) integer pairs in any order and orientation, possibly repeated.
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    lo = np.minimum(pairs[:, 0], pairs[:, 1])
    hi = np.maximum(pairs[:, 0], pairs[:, 1])
    lo, hi = lo[lo != hi], hi[lo != hi]
    if lo.shape[0] == 0:
        return np.zeros((0, 2), dtype=np.int64)
    # One int64 key per edge: a 1-D unique is much faster than unique(axis=0).
    stride = int(hi.max()) + 1
    keys = np.unique(lo * stride + hi)
    return np.stack([keys // stride, keys % stride], axis=1)


def make_graph(
    num_points: int,
    kept: np.ndarray,
    pairs: np.ndarray | list,
    gamma: float = float("nan"),
    builder: str = "",
    stats: dict | None = None,
) -> Graph:
    """Build a :class:`Graph` from raw pairs, with kept and edges made canonical."""
    kept = np.unique(np.asarray(kept, dtype=np.int64))
    return Graph(
        num_points=int(num_points),
        kept=kept,
        edges=canonical_edges(pairs),
        gamma=float(gamma),
        builder=builder,
        stats=dict(stats or {}),
    )


def check_points(points: np.ndarray) -> np.ndarray:
    """Return points as (N, 2) float64; ValueError on bad shape or non-finite values."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        if points.size == 0:
            return np.zeros((0, 2), dtype=np.float64)
        raise ValueError(f"points must have shape (N, 2), got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError("points contain nan or inf")
    return points


def check_descriptors(descriptors: np.ndarray, num_points: int) -> np.ndarray:
    """Return descriptors as (N, D) (dtype kept); ValueError on a mismatch."""
    descriptors = np.asarray(descriptors)
    if descriptors.ndim == 1 and descriptors.size == 0:
        descriptors = descriptors.reshape(0, 1)
    if descriptors.ndim != 2 or descriptors.shape[0] != num_points:
        raise ValueError(
            f"descriptors must have shape ({num_points}, D), got {descriptors.shape}"
        )
    if not np.all(np.isfinite(descriptors)):
        raise ValueError("descriptors contain nan or inf")
    return descriptors


def check_per_point(
    values: np.ndarray | None, num_points: int, name: str
) -> np.ndarray:
    """Return (N,) float64 per-keypoint values (sizes, responses); error if None."""
    if values is None:
        raise ValueError(f"this builder needs `{name}` (one value per keypoint)")
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if values.shape[0] != num_points:
        raise ValueError(f"{name} must have {num_points} values, got {values.shape[0]}")
    if not np.isfinite(values).all():
        raise ValueError(f"{name} contain nan or inf")
    return values


def check_positive(value: float, name: str) -> float:
    """``value`` as a float when it is finite and > 0 (a radius, a scale), else ValueError:
    a negative or NaN radius would give a graph without edges and no word why."""
    value = float(value)
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be > 0 and finite, got {value:g}")
    return value

"""Spatial primitives of AGC against brute force, and the edge bookkeeping helpers."""

from __future__ import annotations

import numpy as np
import pytest

from graph.spatial import closest_pair, nearest_other, sq_dist
from graph.types import canonical_edges


def brute_closest_pair(points, set_a, set_b):
    d2 = sq_dist(points[set_a][:, None, :], points[set_b][None, :, :])
    ia, ib = np.nonzero(d2 == d2.min())
    u, v = set_a[ia], set_b[ib]
    return min(zip(np.minimum(u, v).tolist(), np.maximum(u, v).tolist()))


@pytest.mark.parametrize("sizes", [(3000, 12), (12, 3000), (400, 300), (5, 7)])
@pytest.mark.parametrize("grid", [False, True])
def test_closest_pair_equals_brute_force(sizes, grid):
    """Large against small in both orders (the KD-tree and bounding-box paths), with
    ties on an integer grid."""
    rng = np.random.default_rng(sum(sizes) + grid)
    n = sum(sizes)
    points = rng.uniform(0, 200, (n, 2))
    if grid:
        points = np.round(points / 4) * 4  # many exact distance ties
    order = rng.permutation(n)
    set_a, set_b = np.sort(order[: sizes[0]]), np.sort(order[sizes[0] :])
    want = brute_closest_pair(points, set_a, set_b)
    assert closest_pair(points, set_a, set_b, dense_limit=256) == want
    assert closest_pair(points, set_b, set_a, dense_limit=256) == want


def test_nearest_other_with_a_shared_tree_equals_its_own():
    from scipy.spatial import cKDTree

    points = np.round(np.random.default_rng(1).uniform(0, 50, (500, 2)))
    queries = np.arange(0, 500, 7)
    own = nearest_other(points, queries)
    shared = nearest_other(points, queries, tree=cKDTree(points))
    np.testing.assert_array_equal(own, shared)


def test_canonical_edges_sorts_dedupes_and_orients():
    pairs = np.array([[5, 1], [1, 5], [2, 3], [3, 3], [0, 9], [2, 3]])
    np.testing.assert_array_equal(
        canonical_edges(pairs), np.array([[0, 9], [1, 5], [2, 3]])
    )
    sorted_input = np.array([[0, 1], [0, 4], [2, 3]])
    np.testing.assert_array_equal(canonical_edges(sorted_input), sorted_input)

"""Oracle for AGC: Algorithm 1 written out plainly with networkx and dense arrays.

Slow (O(N²) memory for the similarity matrix, one networkx component search per
fine-graph step) but easy to check line by line against the paper. It shares only
the primitives that must round identically with the fast path: the similarity
blocks, the radius query and the squared distance / centroid routines.
"""

from __future__ import annotations

import networkx as nx
import numpy as np

from .similarity import similarity_blocks, unit_descriptors
from .spatial import candidate_pairs, centroid, sq_dist
from .types import Graph, make_graph


def adaptive_graph_reference(
    points: np.ndarray,
    descriptors: np.ndarray,
    beta: float = 15.0,
    alpha: float = 2.0,
    theta: int = 7,
    gamma_scope: str = "all",
) -> Graph:
    """Same contract as :func:`graph.agc.adaptive_graph` (see there)."""
    from .agc import check_agc_inputs

    points, descriptors = check_agc_inputs(
        points, descriptors, beta, alpha, theta, gamma_scope
    )
    n = points.shape[0]

    # Step 2: coarse graph from radius candidates and the similarity threshold γ.
    sims = dense_similarity(descriptors)
    cand = candidate_pairs(points, beta)
    cand_sims = sims[cand[:, 0], cand[:, 1]]
    if gamma_scope == "all":
        values = sims[np.triu(np.ones((n, n), dtype=bool), k=1)]
    else:
        values = cand_sims
    gamma = float(np.percentile(values, alpha)) if values.size else float("nan")
    graph = nx.Graph()
    graph.add_nodes_from(range(n))
    graph.add_edges_from(cand[cand_sims >= gamma].tolist())

    # Step 3: each vertex still isolated when visited links to its nearest vertex.
    for v in range(n):
        if n > 1 and graph.degree(v) == 0:
            d2 = sq_dist(points, points[v])
            d2[v] = np.inf
            graph.add_edge(v, int(np.argmin(d2)))

    # Step 4: remove components with fewer than θ vertices (none if all are).
    components = list(nx.connected_components(graph))
    if any(len(c) >= theta for c in components):
        for c in components:
            if len(c) < theta:
                graph.remove_nodes_from(c)

    # Step 5: connect the closest-centroid components until the graph is connected.
    while graph.number_of_nodes() > 0 and not nx.is_connected(graph):
        comps = [np.array(sorted(c)) for c in nx.connected_components(graph)]
        comps.sort(key=lambda c: c[0])
        a, b = closest_components(points, comps)
        graph.add_edge(*closest_vertex_pair(points, comps[a], comps[b]))

    kept = np.array(sorted(graph.nodes), dtype=np.int64)
    edges = np.array(list(graph.edges), dtype=np.int64).reshape(-1, 2)
    return make_graph(n, kept, edges, gamma, "agc")


def dense_similarity(descriptors: np.ndarray) -> np.ndarray:
    """(N, N) float32 matrix with c_ij above the diagonal (nan elsewhere)."""
    unit = unit_descriptors(descriptors)
    n = unit.shape[0]
    sims = np.full((n, n), np.nan, dtype=np.float32)
    for a, b, block in similarity_blocks(unit):
        sims[a:b, a:] = block
    return sims


def closest_components(points: np.ndarray, comps: list[np.ndarray]) -> tuple[int, int]:
    """Indices (i < j) of the components with the closest centroids.

    Components are ordered by lowest vertex; ties go to the smallest (i, j).
    """
    cents = np.array([centroid(points, c) for c in comps])
    ids = np.array([c[0] for c in comps])
    i, j = np.triu_indices(len(comps), k=1)
    d2 = sq_dist(cents[i], cents[j])
    k = np.lexsort((ids[j], ids[i], d2))[0]
    return int(i[k]), int(j[k])


def closest_vertex_pair(
    points: np.ndarray, comp_a: np.ndarray, comp_b: np.ndarray
) -> tuple[int, int]:
    """Brute-force closest pair (u, v), u < v, ties to the smallest (u, v)."""
    d2 = sq_dist(points[comp_a][:, None, :], points[comp_b][None, :, :])
    ia, ib = np.nonzero(d2 == d2.min())
    u, v = comp_a[ia], comp_b[ib]
    pairs = sorted(zip(np.minimum(u, v).tolist(), np.maximum(u, v).tolist()))
    return pairs[0]

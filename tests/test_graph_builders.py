"""Fig. "cgm" builders, Delaunay (D-GIMS), DGL conversion and drawing."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import Delaunay

from graph import BUILDERS, CGM_PANELS, Graph, build_graph, delaunay_graph, to_dgl
from graph.draw import draw_graph, draw_graph_grid
from graph.types import canonical_edges


def scene(seed: int = 0, n: int = 150):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(0, 120, (n, 2))
    return dict(
        points=pts,
        descriptors=rng.standard_normal((n, 8)),
        sizes=rng.uniform(2, 30, n),
        responses=rng.uniform(0, 1, n),
    )


def brute_distances(pts: np.ndarray) -> np.ndarray:
    return np.sqrt(((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1))


def edge_set(graph: Graph) -> set[tuple[int, int]]:
    return set(map(tuple, graph.edges.tolist()))


def pairs_where(mask: np.ndarray) -> set[tuple[int, int]]:
    i, j = np.nonzero(np.triu(mask | mask.T, k=1))
    return set(zip(i.tolist(), j.tolist()))


def is_connected(graph: Graph) -> bool:
    seen, stack = {int(graph.kept[0])}, [int(graph.kept[0])]
    adj: dict[int, list[int]] = {}
    for u, v in graph.edges.tolist():
        adj.setdefault(u, []).append(v)
        adj.setdefault(v, []).append(u)
    while stack:
        for w in adj.get(stack.pop(), []):
            if w not in seen:
                seen.add(w)
                stack.append(w)
    return len(seen) == graph.num_kept


# --- the neighbourhood builders against brute force -------------------------------


def test_radius_graph_is_the_epsilon_neighbourhood():
    s = scene()
    d = brute_distances(s["points"])
    graph = build_graph("radius", **s, beta=15.0)
    assert edge_set(graph) == pairs_where(d <= 15.0)
    assert graph.num_kept == len(s["points"]) and np.isnan(graph.gamma)


def test_size_circle_and_capped_radius():
    s = scene(1)
    d = brute_distances(s["points"])
    radii = s["sizes"] / 2
    np.fill_diagonal(d, np.inf)
    assert edge_set(build_graph("size_circle", **s)) == pairs_where(d <= radii[:, None])
    capped = np.minimum(radii, 6.0)
    capped_graph = build_graph("size_or_radius", **s, beta=6.0)
    assert edge_set(capped_graph) == pairs_where(d <= capped[:, None])


def test_stronger_response_links_uphill_to_the_strongest_neighbour():
    s = scene(2)
    resp, beta = s["responses"], 15.0
    d = brute_distances(s["points"])
    expected = set()
    for i in range(len(resp)):
        nbrs = np.flatnonzero((d[i] <= beta) & (resp > resp[i]))
        if nbrs.size:
            j = int(nbrs[np.argmax(resp[nbrs])])
            expected.add((min(i, j), max(i, j)))
    assert edge_set(build_graph("stronger_response", **s, beta=beta)) == expected
    two = build_graph("stronger_response", **s, beta=beta, k=2)
    assert edge_set(two) >= expected and two.num_edges > len(expected)


def test_above_local_mean():
    s = scene(3)
    resp, beta = s["responses"], 15.0
    d = brute_distances(s["points"])
    near = d <= beta  # includes i itself
    local_mean = (near * resp[None, :]).sum(1) / near.sum(1)
    np.fill_diagonal(near, False)
    directed = near & (resp[None, :] > local_mean[:, None])
    graph = build_graph("above_local_mean", **s, beta=beta)
    assert edge_set(graph) == pairs_where(directed)


# --- Delaunay (D-GIMS) ------------------------------------------------------------


def test_delaunay_edges_are_the_triangulation():
    pts = scene(4, 300)["points"]
    tri = Delaunay(pts)
    s = tri.simplices
    sides = np.concatenate([s[:, [0, 1]], s[:, [1, 2]], s[:, [0, 2]]])
    expected = canonical_edges(sides)
    graph = delaunay_graph(pts)
    assert np.array_equal(graph.edges, expected)
    assert graph.num_kept == 300 and graph.num_edges <= 3 * 300 - 6
    assert is_connected(graph)


def test_delaunay_edges_satisfy_the_empty_circle_property():
    pts = scene(5, 60)["points"]
    graph = delaunay_graph(pts)
    tri = Delaunay(pts)
    for a, b, c in tri.simplices:
        # Circumcircle of each triangle holds no other point.
        (ax, ay), (bx, by), (cx, cy) = pts[a], pts[b], pts[c]
        dd = 2 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
        a2, b2, c2 = ax**2 + ay**2, bx**2 + by**2, cx**2 + cy**2
        ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / dd
        uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / dd
        r2 = (ax - ux) ** 2 + (ay - uy) ** 2
        others = np.setdiff1d(np.arange(len(pts)), [a, b, c])
        assert np.all(((pts[others] - [ux, uy]) ** 2).sum(1) >= r2 * (1 - 1e-9))
        for u, v in ((a, b), (b, c), (a, c)):
            assert (min(u, v), max(u, v)) in edge_set(graph)


@pytest.mark.parametrize("pts,edges", [
    (np.zeros((0, 2)), []),
    (np.zeros((1, 2)), []),
    (np.array([[0.0, 0.0], [3.0, 4.0]]), [[0, 1]]),
    # Collinear: a chain in order along the line.
    (np.array([[0.0, 0.0], [2.0, 2.0], [1.0, 1.0]]), [[0, 2], [1, 2]]),
    (np.array([[5.0, 5.0]] * 4), [[0, 1], [0, 2], [0, 3]]),  # one spot: a star
    (
        np.array([[0.0, 0.0], [0.0, 0.0], [4.0, 0.0], [0.0, 4.0]]),
        [[0, 1], [0, 2], [0, 3], [2, 3]],
    ),
])
def test_delaunay_degenerate_inputs(pts, edges):
    graph = delaunay_graph(pts)
    assert graph.edges.tolist() == edges
    assert graph.num_kept == len(pts)


def test_delaunay_with_sift_like_duplicates_is_connected():
    rng = np.random.default_rng(6)
    base = rng.uniform(0, 100, (80, 2))
    pts = base[rng.integers(0, 80, 200)]
    graph = delaunay_graph(pts)
    assert graph.num_kept == 200 and is_connected(graph)
    assert np.all(graph.edges[:, 0] < graph.edges[:, 1])


# --- registry, DGL, drawing -------------------------------------------------------


def test_every_builder_returns_a_valid_graph():
    s = scene(7, 120)
    assert set(CGM_PANELS.values()) == set(BUILDERS)
    for name in BUILDERS:
        graph = build_graph(name, **s)
        assert isinstance(graph, Graph) and graph.builder == name
        assert graph.num_points == 120
        if graph.num_edges:
            assert np.all(graph.edges[:, 0] < graph.edges[:, 1])
            assert np.all(np.isin(graph.edges, graph.kept))
        none = np.zeros(0)
        empty = build_graph(name, np.zeros((0, 2)), np.zeros((0, 8)), none, none)
        assert empty.num_kept == 0 and empty.num_edges == 0


def test_builder_errors_are_clear():
    s = scene()
    with pytest.raises(ValueError, match="unknown graph builder"):
        build_graph("knn", **s)
    with pytest.raises(ValueError, match="sizes"):
        build_graph("size_circle", s["points"])
    with pytest.raises(ValueError, match="descriptors"):
        build_graph("agc", s["points"])
    with pytest.raises(TypeError):
        build_graph("radius", **s, radius=3.0)  # misspelt parameter


@pytest.mark.parametrize("name, params, says", [
    ("radius", dict(beta=-1.0), "beta must be > 0 and finite, got -1"),
    ("radius", dict(beta=float("nan")), "beta must be > 0 and finite, got nan"),
    ("size_circle", dict(scale=0.0), "scale must be > 0"),
    ("size_or_radius", dict(beta=0.0), "beta must be > 0"),
    ("stronger_response", dict(beta=-2.0), "beta must be > 0"),
    ("above_local_mean", dict(beta=float("inf")), "beta must be > 0 and finite")])
def test_radii_that_would_leave_no_edge_are_refused(name, params, says):
    """A negative or NaN radius gave a graph without a single edge, and no word why."""
    with pytest.raises(ValueError, match=says):
        build_graph(name, **scene(), **params)


def test_nan_sizes_are_refused_by_the_size_builders():
    s = scene()
    s["sizes"] = np.where(np.arange(len(s["sizes"])) == 3, np.nan, s["sizes"])
    with pytest.raises(ValueError, match="sizes contain nan or inf"):
        build_graph("size_circle", **s)


def test_to_dgl_has_both_directions_and_no_self_loops():
    import dgl  # a broken DGL install must fail here, not skip

    s = scene(8, 200)
    s["points"] = s["points"] * 3  # sparse: small components get removed
    graph = build_graph("agc", **s, theta=10)
    assert graph.removed.size > 0  # so local re-indexing is exercised
    g = to_dgl(graph)
    assert isinstance(g, dgl.DGLGraph)
    assert g.num_nodes() == graph.num_kept and g.num_edges() == 2 * graph.num_edges
    src, dst = (t.numpy() for t in g.edges())
    assert np.all(src != dst)
    local = graph.local_edges()
    both = set(map(tuple, local.tolist())) | set(map(tuple, local[:, ::-1].tolist()))
    assert set(zip(src.tolist(), dst.tolist())) == both
    empty = to_dgl(build_graph("agc", np.zeros((1, 2)), np.ones((1, 4))))
    assert empty.num_nodes() == 1 and empty.num_edges() == 0


def test_drawing_writes_images(tmp_path):
    s = scene(9, 80)
    image = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    agc = build_graph("agc", **s, theta=10)
    one = draw_graph(image, s["points"], agc, tmp_path / "agc.png", title="(h) AGC")
    panels = {
        f"({k}) {v}": None if v == "keypoints" else build_graph(v, **s)
        for k, v in CGM_PANELS.items()
    }
    grid = draw_graph_grid(image, s["points"], panels, tmp_path / "cgm.png")
    for path in (one, grid):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

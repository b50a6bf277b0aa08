"""AGC: the fast implementation against the networkx oracle, and Algorithm 1's rules."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import scipy.sparse as sp
import skimage.data
import torch
from scipy.sparse.csgraph import connected_components

from graph import Graph, adaptive_graph
from graph.agc import (
    candidate_similarities,
    component_labels,
    kept_vertices,
    link_isolated,
)
from graph.agc_reference import dense_similarity
from graph.percentile import PairPercentile, run_passes
from graph.similarity import (
    block_ranges,
    map_similarity_blocks,
    one_torch_thread,
    similarity_blocks,
    unit_descriptors,
)
from graph.spatial import candidate_pairs


# --- fixtures -------------------------------------------------------------------------


def random_scene(seed: int, n: int, kind: str, dim: int = 16):
    """Points in a 200×200 image and descriptors, of one of several layouts."""
    rng = np.random.default_rng(seed)
    if kind == "uniform":
        pts = rng.uniform(0, 200, (n, 2))
    elif kind == "clustered":
        centres = rng.uniform(0, 200, (max(1, n // 25), 2))
        pts = centres[rng.integers(0, len(centres), n)] + rng.normal(0, 6, (n, 2))
    elif kind == "grid":  # integer positions: many exact distance ties
        pts = rng.integers(0, 60, (n, 2)).astype(np.float64)
    elif kind == "duplicates":  # SIFT-like repeated locations
        base = rng.uniform(0, 200, (max(1, n // 3), 2))
        pts = base[rng.integers(0, len(base), n)]
    else:
        raise ValueError(kind)
    desc = rng.standard_normal((n, dim)).astype(np.float32)
    return pts, desc


@pytest.fixture(scope="module")
def sift_scene():
    """The 1500 strongest SIFT keypoints of scikit-image's astronaut photograph."""
    image = skimage.data.astronaut()
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    kps = cv2.SIFT_create(contrastThreshold=0.001, edgeThreshold=80).detect(grey, None)
    kps = sorted(kps, key=lambda k: -k.response)[:1500]
    pts = np.array([k.pt for k in kps], dtype=np.float64)
    return image, pts


def assert_valid(graph: Graph) -> None:
    """Invariants every Graph must satisfy."""
    e, kept = graph.edges, graph.kept
    assert e.dtype == np.int64 and e.ndim == 2 and e.shape[1] == 2
    assert kept.dtype == np.int64 and np.all(np.diff(kept) > 0)
    if e.size:
        assert np.all(e[:, 0] < e[:, 1])
        assert np.all(np.isin(e, kept))
        order = np.lexsort((e[:, 1], e[:, 0]))
        assert np.array_equal(order, np.arange(len(e)))
        assert len(np.unique(e, axis=0)) == len(e)
    assert np.all((kept >= 0) & (kept < graph.num_points))


def is_connected(graph: Graph) -> bool:
    k = graph.num_kept
    if k <= 1:
        return True
    local = graph.local_edges()
    adj = sp.coo_matrix((np.ones(len(local)), (local[:, 0], local[:, 1])), shape=(k, k))
    return connected_components(adj, directed=False)[0] == 1


def assert_same(fast: Graph, ref: Graph) -> None:
    assert np.array_equal(fast.kept, ref.kept)
    assert np.array_equal(fast.edges, ref.edges)
    assert fast.gamma == ref.gamma or (np.isnan(fast.gamma) and np.isnan(ref.gamma))


# --- fast == oracle ---------------------------------------------------------------

CASES = [
    (seed, n, kind)
    for seed, (n, kind) in enumerate(
        [(0, "uniform"), (1, "uniform"), (2, "uniform"), (3, "grid"), (7, "duplicates"),
         (40, "uniform"), (60, "grid"), (90, "duplicates"), (150, "clustered"),
         (220, "uniform"), (300, "grid"), (350, "duplicates"), (420, "clustered"),
         (500, "uniform"), (500, "clustered")]
    )
]


@pytest.mark.parametrize("seed,n,kind", CASES)
def test_fast_equals_reference_random(seed, n, kind):
    pts, desc = random_scene(seed, n, kind)
    fast = adaptive_graph(pts, desc, beta=15.0, alpha=2.0, theta=7)
    ref = adaptive_graph(pts, desc, beta=15.0, alpha=2.0, theta=7, impl="reference")
    assert_valid(fast)
    assert_same(fast, ref)
    assert is_connected(fast)


@pytest.mark.parametrize("beta,alpha,theta,scope", [
    (0.0, 2.0, 7, "all"),
    (8.0, 0.0, 1, "all"),
    (25.0, 50.0, 3, "all"),
    (12.0, 100.0, 7, "all"),
    (15.0, 2.0, 7, "candidates"),
    (30.0, 37.5, 12, "candidates"),
])
def test_fast_equals_reference_parameters(beta, alpha, theta, scope):
    pts, desc = random_scene(11, 260, "clustered", dim=5)
    fast = adaptive_graph(pts, desc, beta, alpha, theta, gamma_scope=scope)
    ref = adaptive_graph(
        pts, desc, beta, alpha, theta, gamma_scope=scope, impl="reference"
    )
    assert_same(fast, ref)
    assert is_connected(fast)


@pytest.mark.parametrize("descriptor", ["random", "colour"])
def test_fast_equals_reference_sift(sift_scene, descriptor):
    image, pts = sift_scene
    if descriptor == "random":
        desc = np.random.default_rng(5).standard_normal((len(pts), 128))
    else:  # the pixel colour: 3-D, strongly correlated, many near-equal similarities
        xy = np.round(pts).astype(int).clip(0, 511)
        desc = image[xy[:, 1], xy[:, 0]].astype(np.float64) + 1.0
    fast = adaptive_graph(pts, desc)
    ref = adaptive_graph(pts, desc, impl="reference")
    assert_valid(fast)
    assert_same(fast, ref)
    assert is_connected(fast)
    assert fast.num_edges > len(pts)  # a real graph, not a tree of fallback links


def test_fast_graph_does_not_depend_on_the_thread_count(sift_scene):
    """1.1 M pairs: the parallel first pass; every thread count gives the oracle's graph."""
    _, pts = sift_scene
    desc = np.random.default_rng(8).standard_normal((len(pts), 128))
    before = torch.get_num_threads()
    graphs = []
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            graphs.append(adaptive_graph(pts, desc))
            assert torch.get_num_threads() == threads  # restored after the call
    finally:
        torch.set_num_threads(before)
    ref = adaptive_graph(pts, desc, impl="reference")
    for graph in graphs:
        assert_same(graph, ref)


# --- similarity blocks ------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 7, 300, 1100])
@pytest.mark.parametrize("workers", [1, 2, 3])
def test_parallel_blocks_equal_sequential_blocks(n, workers):
    unit = unit_descriptors(np.random.default_rng(n).standard_normal((n, 24)))
    sequential = [(a, b, blk.copy()) for a, b, blk in similarity_blocks(unit)]
    parallel = list(map_similarity_blocks(unit, lambda a, b, blk: (a, b, blk.copy()), workers))
    assert [(a, b) for a, b, _ in parallel] == block_ranges(n)
    for (a, b, x), (c, d, y) in zip(sequential, parallel):
        assert (a, b) == (c, d)
        np.testing.assert_array_equal(x, y)  # nan where they are not pairs, in both


def test_blocks_cover_the_upper_triangle_once():
    n = 1100
    unit = unit_descriptors(np.random.default_rng(0).standard_normal((n, 8)))
    count = sum(int(np.count_nonzero(~np.isnan(blk))) for _, _, blk in similarity_blocks(unit))
    assert count == n * (n - 1) // 2
    assert len(block_ranges(n)) >= 8  # enough blocks for the threads to share


def test_one_torch_thread_nests_and_restores():
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        with one_torch_thread():
            assert torch.get_num_threads() == 1
            with one_torch_thread():
                assert torch.get_num_threads() == 1
            assert torch.get_num_threads() == 1  # the inner exit does not restore
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


# --- γ (Eq. 2) --------------------------------------------------------------------


@pytest.mark.parametrize(
    "n,alpha", [(2, 2.0), (3, 50.0), (17, 2.0), (64, 0.0), (64, 100.0), (120, 33.3)]
)
def test_gamma_is_numpy_percentile_of_all_pairs(n, alpha):
    pts, desc = random_scene(n, n, "uniform", dim=7)
    graph = adaptive_graph(pts, desc, alpha=alpha)
    sims = dense_similarity(desc)
    upper = sims[np.triu_indices(n, k=1)]
    assert graph.gamma == float(np.percentile(upper, alpha))
    # The canonical float32 values are the cosine similarities (checked in float64).
    unit = desc / np.linalg.norm(desc.astype(np.float64), axis=1, keepdims=True)
    exact = (unit @ unit.T)[np.triu_indices(n, k=1)]
    np.testing.assert_allclose(upper, exact, atol=1e-6)


def test_gamma_candidates_scope_uses_only_radius_pairs():
    pts, desc = random_scene(3, 200, "uniform")
    graph = adaptive_graph(pts, desc, beta=20.0, alpha=10.0, gamma_scope="candidates")
    cand = candidate_pairs(pts, 20.0)
    sims = dense_similarity(desc)[cand[:, 0], cand[:, 1]]
    assert graph.gamma == float(np.percentile(sims, 10.0))


def _stream(values: np.ndarray, chunk: int):
    """Blocks of a flat value array, padded with nan like the similarity blocks."""
    def blocks():
        for s in range(0, values.size, chunk):
            block = np.full((2, chunk), np.nan, dtype=np.float32)
            part = values[s : s + chunk]
            block[0, : part.size] = part
            yield block
    return blocks


@pytest.mark.parametrize(
    "dist", ["normal", "ties", "constant", "signed_zero", "two_values"]
)
@pytest.mark.parametrize("alpha", [0.0, 2.0, 50.0, 97.5, 100.0])
def test_blocked_selection_equals_numpy_percentile(dist, alpha):
    """Force every path of the selection (histogram passes, missed brackets)."""
    rng = np.random.default_rng(int(alpha * 10))
    k = 30_000
    zeros = np.where(rng.random(k) < 0.5, -0.0, 0.0)
    next_float = np.nextafter(np.float32(0.1), np.float32(1))
    values = {
        "normal": rng.normal(0, 0.1, k),
        "ties": rng.integers(-3, 4, k) / 4.0,
        "constant": np.full(k, 0.25),
        "signed_zero": np.where(rng.random(k) < 0.8, zeros, rng.normal(0, 1, k)),
        "two_values": np.where(rng.random(k) < 0.3, 0.1, next_float),
    }[dist].astype(np.float32)
    expected = float(np.percentile(values, alpha))
    good = lambda m: rng.choice(values, m)  # noqa: E731
    misleading = lambda m: np.full(m, 0.9, np.float32)  # noqa: E731
    for sample in (None, good, misleading):
        # A tiny cap forces histogram passes; the misleading sample, missed brackets.
        tracker = PairPercentile(k, alpha, sample, cap=500)
        run_passes(tracker, _stream(values, 4096))
        assert tracker.gamma == expected
        assert sample is not None or tracker.passes >= 2


@pytest.mark.parametrize("alpha", [0.0, 2.0, 7.0, 50.0, 100.0])
def test_clustered_sample_brackets_and_stays_exact(alpha):
    """A 2-D sample (rows = clusters of pairs) places the bracket; the answer is exact."""
    rng = np.random.default_rng(int(alpha) + 3)
    k = 200_000
    # Strong row effects: each cluster has its own offset, as similar descriptors do.
    values = (rng.normal(0, 0.1, k) + np.repeat(rng.normal(0, 0.05, 400), 500)).astype(np.float32)
    expected = float(np.percentile(values, alpha))
    rows = lambda m: values[: 500 * 40].reshape(40, 500)  # noqa: E731  40 whole clusters
    misleading = lambda m: np.full((8, 16), 0.9, np.float32)  # noqa: E731
    for sample in (rows, misleading):
        tracker = PairPercentile(k, alpha, sample, cap=20_000)
        run_passes(tracker, _stream(values, 4096))
        assert tracker.gamma == expected
    # With room to keep its inside, the honest sample's bracket needs one pass: the
    # row spread widened it enough to hold both ranks.
    tracker = PairPercentile(k, alpha, rows, cap=k // 2)
    run_passes(tracker, _stream(values, 4096))
    assert tracker.passes == 1 and tracker.gamma == expected


# --- Algorithm 1 steps ---------------------------------------------------------------


def test_isolated_vertices_are_visited_in_order():
    # 0 links to 1; 1 is then no longer isolated; 2's nearest is 1.
    pts = np.array([[0.0, 0.0], [100.0, 0.0], [250.0, 0.0]])
    links = link_isolated(pts, np.zeros((0, 2), np.int64))
    assert links.tolist() == [[0, 1], [2, 1]]


def test_isolated_nearest_ties_go_to_lowest_index():
    pts = np.array([[0.0, 0.0], [10.0, 0.0], [-10.0, 0.0], [0.0, 10.0]])
    links = link_isolated(pts, np.zeros((0, 2), np.int64))
    # 0 is equidistant from 1, 2, 3 → 1; 1, the target, is skipped; 2 → 0; 3 → 0.
    assert links.tolist() == [[0, 1], [2, 0], [3, 0]]


def test_no_candidate_pairs_still_links_isolated_vertices():
    pts = np.array([[0.0, 0.0], [50.0, 0.0], [0.0, 70.0], [300.0, 300.0]])
    graph = adaptive_graph(pts, np.eye(4), beta=15.0, theta=7)
    assert graph.stats["coarse_edges"] == 0 and graph.stats["isolated_links"] >= 2
    # No component reaches θ, so none is removed.
    assert graph.num_kept == 4 and is_connected(graph)


def test_removed_components_are_exactly_those_below_theta():
    for seed in range(4):
        pts, desc = random_scene(seed, 300, "clustered")
        theta = 9
        graph = adaptive_graph(pts, desc, theta=theta)
        cand = candidate_pairs(pts, 15.0)
        sims, gamma = candidate_similarities(desc, cand, 2.0, "all")
        coarse = cand[sims >= gamma]
        edges = np.concatenate([coarse, link_isolated(pts, coarse)])
        labels = component_labels(len(pts), edges)
        sizes = np.bincount(labels)
        small = sizes[labels] < theta
        assert sizes.max() >= theta
        assert np.array_equal(graph.removed, np.flatnonzero(small))
        assert np.array_equal(kept_vertices(labels, theta), graph.kept)


def test_fine_graph_repeats_until_connected():
    # Two pairs of mutually nearest clusters: one pass would leave two islands.
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [40.0, 0.0], [400.0, 0.0], [440.0, 0.0]])
    pts = np.concatenate([c + rng.normal(0, 2, (8, 2)) for c in centres])
    graph = adaptive_graph(pts, np.ones((32, 4)), beta=10.0, theta=7)
    assert graph.stats["components_before_fine"] == 4
    assert graph.stats["fine_links"] == 3 and is_connected(graph)


TIE_SCENES = [  # (x, y, rings) of square clusters; found to expose tie-breaking errors
    [(0, 200, 1), (0, 100, 2), (150, 150, 2), (100, 200, 2), (50, 150, 1)],
    [(150, 50, 1), (100, 0, 1), (150, 150, 2), (150, 200, 1), (200, 150, 2),
     (100, 50, 2), (150, 0, 1), (50, 200, 2)],
    [(100, 0, 2), (100, 150, 2), (150, 0, 2), (100, 50, 1), (150, 200, 2),
     (150, 50, 1), (50, 50, 1), (200, 50, 2)],  # ties after merges
]


@pytest.mark.parametrize("centres", TIE_SCENES)
def test_fine_graph_breaks_centroid_ties_like_the_oracle(centres):
    # Square clusters on a 50-px lattice: centroids are exact and many pairs tie.
    square = np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]], dtype=np.float64)
    pts = np.concatenate([
        np.array([x, y]) + k * square for x, y, n in centres for k in range(1, n + 1)
    ])
    desc = np.ones((len(pts), 3))
    fast = adaptive_graph(pts, desc, beta=5.0, theta=4)
    assert fast.stats["components_before_fine"] == len(centres)
    assert_same(fast, adaptive_graph(pts, desc, beta=5.0, theta=4, impl="reference"))


def test_all_components_below_theta_removes_nothing():
    pts, desc = random_scene(1, 30, "uniform")
    graph = adaptive_graph(pts, desc, beta=1.0, theta=50)
    assert graph.num_kept == 30 and graph.removed.size == 0 and is_connected(graph)


# --- edge cases ----------------------------------------------------------------------


@pytest.mark.parametrize("n", [0, 1, 2, 3])
def test_tiny_inputs(n):
    pts, desc = random_scene(n, n, "uniform")
    for impl in ("fast", "reference"):
        graph = adaptive_graph(pts, desc, impl=impl)
        assert_valid(graph)
        assert graph.num_kept == n and is_connected(graph)
        if n < 3:
            assert graph.num_edges == max(0, n - 1)
    assert np.isnan(adaptive_graph(pts[:1], desc[:1]).gamma)


def test_all_points_at_one_spot_and_zero_descriptors():
    pts = np.full((40, 2), 7.5)
    desc = np.zeros((40, 3))
    desc[::2, 0] = 1.0  # half zero (similarity 0), half identical
    fast = adaptive_graph(pts, desc)
    ref = adaptive_graph(pts, desc, impl="reference")
    assert_same(fast, ref)
    assert_valid(fast)
    assert fast.num_kept == 40 and is_connected(fast)


@pytest.mark.parametrize("dim", [1, 2, 300])
def test_any_descriptor_dimension(dim):
    pts, desc = random_scene(dim, 120, "clustered", dim=dim)
    assert_same(adaptive_graph(pts, desc), adaptive_graph(pts, desc, impl="reference"))


def test_large_sets_use_the_streaming_path():
    """k > cap: the sampled bracket and block passes; still equal to the oracle."""
    pts, desc = random_scene(9, 2200, "uniform", dim=32)  # k ≈ 2.4 M > 2^21
    pts *= 4.0
    fast = adaptive_graph(pts, desc, beta=15.0)
    ref = adaptive_graph(pts, desc, beta=15.0, impl="reference")
    assert_same(fast, ref)


def test_candidate_pairs_are_all_pairs_within_beta_sorted():
    pts, _ = random_scene(4, 300, "grid")  # integer positions: distances equal to β
    cand = candidate_pairs(pts, 5.0)
    dist = np.sqrt(((pts[:, None] - pts[None]) ** 2).sum(-1))
    i, j = np.nonzero(np.triu(dist <= 5.0, k=1))
    assert np.array_equal(cand, np.stack([i, j], axis=1))


def test_local_edges_index_into_kept():
    pts, desc = random_scene(2, 200, "clustered")
    graph = adaptive_graph(pts, desc, theta=10)
    assert np.array_equal(graph.kept[graph.local_edges()], graph.edges)


@pytest.mark.parametrize("edges, vertex", [([[0, 1], [2, 4]], 1), ([[0, 5]], 5)])
def test_local_edges_refuse_an_edge_to_a_removed_vertex(edges, vertex):
    """A hand-made graph's edge to removed vertex 1 was re-indexed onto kept vertex 2."""
    from graph.types import Graph
    graph = Graph(6, kept=np.array([0, 2, 4]), edges=np.array(edges))
    with pytest.raises(ValueError, match=f"an edge ends at vertex {vertex}, which is not kept"):
        graph.local_edges()


@pytest.mark.parametrize("bad", [
    dict(points=np.zeros((3, 3))), dict(descriptors=np.zeros((4, 8))), dict(beta=-1.0),
    dict(alpha=101.0), dict(theta=-2), dict(theta=float("nan")), dict(gamma_scope="local"),
    dict(impl="gpu"),
    dict(points=np.array([[0.0, np.nan], [1, 1], [2, 2]])),
])
def test_bad_arguments_raise(bad):
    args = dict(points=np.zeros((3, 2)), descriptors=np.ones((3, 8)))
    args.update(bad)
    with pytest.raises(ValueError):
        adaptive_graph(**args)


def test_unit_descriptors_keep_zero_rows_zero():
    unit = unit_descriptors(np.array([[3.0, 4.0], [0.0, 0.0]])).numpy()
    np.testing.assert_allclose(unit, [[0.6, 0.8], [0.0, 0.0]], rtol=1e-6)


def test_a_radius_that_links_too_many_pairs_is_refused_before_the_search(monkeypatch):
    """β near the image's size would link all N(N-1)/2 pairs; the count decides, exactly."""
    import graph.spatial as spatial
    pts, desc = random_scene(4, 300, "grid")
    exact = len(candidate_pairs(pts, 5.0))
    monkeypatch.setattr(spatial, "MAX_RADIUS_PAIRS", exact)
    assert len(candidate_pairs(pts, 5.0)) == exact          # at the cap: allowed
    monkeypatch.setattr(spatial, "MAX_RADIUS_PAIRS", exact - 1)
    with pytest.raises(ValueError, match=f"links {exact:,} pairs of the 300 keypoints"):
        candidate_pairs(pts, 5.0)
    with pytest.raises(ValueError, match="lower it"):
        adaptive_graph(pts, desc, beta=5.0)

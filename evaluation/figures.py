"""The evaluation's figures (matplotlib, headless: ``matplotlib.figure.Figure`` saved with Agg).

* ``plot_match_numbers``: Fig. "Match Number" — every method's per-pair match numbers (RANSAC
  inliers), sorted, plus the GT-correct matches;
* ``plot_corner_errors``: each method's cumulative corner-error curve, the curve whose area up
  to a threshold is the AUC table's AUC@threshold;
* ``compare_graphs`` + ``draw_graph_comparison``: Fig. "Comparison of graph construction
  methods" (a)–(h) on one image, with per-panel statistics;
* ``plot_param_grid``: the β/α/θ parameter analysis (Figs. "parameter1/2");
* ``draw_pair_pictures``: match pictures (RANSAC inliers as red lines, matching/viz), and the
  same matches coloured by their error under the true H.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from evaluation.paper_numbers import label
from graph.agc import ALPHA, BETA, THETA
from common.atomic_files import atomic_write

CGM_TITLES = {
    "a": "SIFT keypoints",
    "b": "within the SIFT size circle",
    "c": "within a fixed distance β",
    "d": "within min(SIFT size, β)",
    "e": "Delaunay triangulation",
    "f": "to stronger responses within β",
    "g": "above the local mean response",
    "h": "AGC (ours)",
}
BUILDER_PARAMS = {"radius": ("beta",), "size_or_radius": ("beta",),
                  "stronger_response": ("beta",), "above_local_mean": ("beta",),
                  "agc": ("beta", "alpha", "theta")}


def _save(fig: Figure, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    # whole or not at all, as the tables (the temporary keeps the suffix savefig reads)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=130))
    return path


def plot_match_numbers(records: dict, path: Path, title: str,
                       correct_threshold: float = 3.0) -> Path:
    """records: method -> list of PairRecord. Per-pair counts sorted ascending, one line each."""
    fig = Figure(figsize=(11, 4.2))
    axes = fig.subplots(1, 2)
    for ax, key, name in ((axes[0], "inliers", "match number (RANSAC inliers)"),
                          (axes[1], "correct", f"GT-correct matches (< {correct_threshold:g} px)")):
        for method, recs in records.items():
            values = np.sort([getattr(r, key) for r in recs])
            ax.plot(np.arange(1, len(values) + 1), values, marker="." if len(values) < 40 else None,
                    label=f"{label(method)} (mean {values.mean():.0f})" if len(values) else method)
        ax.set_xlabel("pairs, sorted by the count")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    return _save(fig, path)


def plot_corner_errors(records: dict, path: Path, title: str,
                       thresholds=(5.0, 10.0, 25.0)) -> Path:
    """records: method -> list of PairRecord. The share of pairs (%) whose corner error is at
    most x px, for x up to the largest threshold; a failed pair never gets below any x, and a
    pair whose method raised is left out, as in the AUC table. Drawn as the AUC integrates
    it (metrics.pose_auc): straight between the sorted errors from (0, 0); a step drawing
    held a smaller area (SSN's AUC@10 48.9 drawn against 63.5 in the table, on 3 pairs)."""
    top = max(thresholds)
    x = np.linspace(0.0, top, 501)
    fig = Figure(figsize=(6.4, 4.4))
    ax = fig.subplots()
    for method, recs in records.items():
        errors = np.sort([r.corner_error for r in recs if not r.error])
        if not len(errors):
            continue
        finite = errors[np.isfinite(errors)]
        share = 100.0 * np.interp(x, np.concatenate([[0.0], finite]),
                                  np.arange(len(finite) + 1) / len(errors))
        ax.plot(x, share, label=f"{label(method)} ({len(errors)} pairs)")
    for t in thresholds:
        ax.axvline(t, color="0.6", linestyle=":", linewidth=1)
    ax.set_xlim(0, top)
    ax.set_ylim(0, 100)
    ax.set_xlabel("mean corner error (px)")
    ax.set_ylabel("pairs with at most this error (%)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(title)
    return _save(fig, path)


def graph_stats(graph) -> dict:
    """Counts that tell the constructions apart: isolated vertices and components."""
    kept = graph.kept
    local = graph.local_edges()
    k = len(kept)
    degree = np.bincount(local.ravel(), minlength=k) if k else np.zeros(0, int)
    if k:
        adj = coo_matrix((np.ones(len(local)), (local[:, 0], local[:, 1])), shape=(k, k))
        n_comp, labels = connected_components(adj, directed=False)
        largest = int(np.bincount(labels).max())
    else:
        n_comp, largest = 0, 0
    return dict(vertices=k, removed=graph.num_points - k, edges=graph.num_edges,
                isolated=int((degree == 0).sum()), components=int(n_comp),
                largest_component=largest, mean_degree=float(degree.mean()) if k else 0.0)


def compare_graphs(points, descriptors, sizes, responses, beta=BETA, alpha=ALPHA,
                   theta=THETA) -> list[dict]:
    """Every construction of Fig. "cgm" on one keypoint set: letter, builder, graph, time, stats."""
    from graph.builders import CGM_PANELS, build_graph
    params = dict(beta=float(beta), alpha=float(alpha), theta=int(theta))
    panels = []
    for letter, builder in CGM_PANELS.items():
        kwargs = {k: params[k] for k in BUILDER_PARAMS.get(builder, ())}
        t = time.perf_counter()
        graph = build_graph(builder, points, descriptors, sizes=sizes, responses=responses,
                            **kwargs)
        panels.append(dict(letter=letter, builder=builder, title=CGM_TITLES[letter], graph=graph,
                           seconds=time.perf_counter() - t, **graph_stats(graph)))
    return panels


def draw_graph_comparison(image, points, panels: list[dict], path: Path) -> Path:
    """A 2×4 grid of the panels over the image, each titled with its statistics."""
    from graph.draw import draw_graph_grid
    graphs = {}
    for p in panels:
        stats = (f"{p['vertices']} v, {p['edges']} e, {p['isolated']} isolated, "
                 f"{p['components']} comp.")
        title = f"({p['letter']}) {p['title']}\n{stats}"
        graphs[title] = None if p["letter"] == "a" else p["graph"]   # (a): the keypoints alone
    return draw_graph_grid(image, points, graphs, path, ncols=4)


def plot_param_grid(rows: list[dict], path: Path, defaults=(BETA, ALPHA, THETA),
                    title: str = "") -> Path:
    """Per parameter: inliers (others at their defaults where the grid has them; best and mean
    over the others) and the mean graph+matching+RANSAC time; plus time vs inliers."""
    rows = [r for r in rows if not r.get("error")]
    fig = Figure(figsize=(15, 3.8))
    axes = fig.subplots(1, 4)
    names = ("beta", "alpha", "theta")
    default = dict(zip(names, defaults))
    symbols = {"beta": "β (px)", "alpha": "α (percentile)", "theta": "θ (vertices)"}
    for ax, name in zip(axes, names):
        others = [n for n in names if n != name]
        values = sorted({r[name] for r in rows})
        best = [max(r["inliers"] for r in rows if r[name] == v) for v in values]
        mean = [np.mean([r["inliers"] for r in rows if r[name] == v]) for v in values]
        at_default = [next((r["inliers"] for r in rows if r[name] == v
                            and all(r[o] == default[o] for o in others)), np.nan) for v in values]
        ax.plot(values, best, "^-", label="best over the others")
        ax.plot(values, mean, "o-", label="mean over the others")
        if np.isfinite(at_default).any():
            ax.plot(values, at_default, "s--", label="others at default")
        ax.set_xlabel(symbols[name])
        ax.set_ylabel("matches (RANSAC inliers)")
        ax.grid(alpha=0.3)
        twin = ax.twinx()
        twin.plot(values, [np.mean([r["time_s"] for r in rows if r[name] == v]) for v in values],
                  color="grey", alpha=0.6, label="time")
        twin.set_ylabel("graph+matching+RANSAC s", color="grey")
        ax.legend(fontsize=7)
    ax = axes[3]
    ax.scatter([r["time_s"] for r in rows], [r["inliers"] for r in rows], s=8, alpha=0.6)
    d = [r for r in rows if (r["beta"], r["alpha"], r["theta"]) == tuple(defaults)]
    if d:
        ax.scatter([d[0]["time_s"]], [d[0]["inliers"]], s=60, c="red",
                   label=f"default {tuple(defaults)}")
        ax.legend(fontsize=7)
    ax.set_xlabel("graph+matching+RANSAC s")
    ax.set_ylabel("matches (RANSAC inliers)")
    ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def draw_pair_pictures(pair, predictions: dict, folder: Path) -> list[Path]:
    """predictions: method -> (PairRecord, cached arrays). Two PNGs per method: the paper's
    (RANSAC inliers as red lines) and ``__errors`` (every match coloured by its error under
    the true H)."""
    from datasets.ground_truth import reprojection_error
    from matching.io import save_image
    from matching.pipeline import match_endpoints
    from matching.viz import draw_match_errors, draw_matches
    image0, image1, _ = pair.load()
    written = []
    for method, (rec, z) in predictions.items():
        lines = [f"{label(method)}: {rec.inliers} inliers / {rec.matches} matches",
                 f"GT-correct {rec.correct}, keypoints {rec.keypoints0}/{rec.keypoints1}"]
        picture = draw_matches(image0, image1, z["keypoints0"], z["keypoints1"], z["matches"],
                               z["inliers"], lines)
        ends1 = match_endpoints(z["keypoints1"], z["matches"], z.get("refined1"))
        errors = np.full(len(ends1), np.nan)
        ok = np.isfinite(ends1).all(axis=1)
        errors[ok] = reprojection_error(np.asarray(z["keypoints0"])[ok], ends1[ok], z["H_true"])
        by_error = draw_match_errors(image0, image1, z["keypoints0"], ends1, errors, lines[:1])
        for suffix, image in (("", picture), ("__errors", by_error)):
            path = Path(folder) / f"{pair.file_stem}__{method}{suffix}.png"
            save_image(path, image)
            written.append(path)
    return written

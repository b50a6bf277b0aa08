"""Draw keypoint graphs over an image, for the paper's Fig. "cgm" (matplotlib).

Usage: ``draw_graph(image_bgr, points, graph, "out.png", title="(h) AGC")`` for one
panel, ``draw_graph_grid(image_bgr, points, {"(a) keypoints": None, ...}, "grid.png")``
for several side by side.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from .types import Graph

# Figures are built with matplotlib.figure.Figure, not pyplot: no global backend
# state is touched and saving renders with Agg, headless.

EDGE_COLOR = "#00e5ff"
KEPT_COLOR = "#ff3d00"
REMOVED_COLOR = "#ffffff"


def plot_graph(
    ax,
    image_bgr: np.ndarray,
    points: np.ndarray,
    graph: Graph | None,
    title: str | None = None,
) -> None:
    """Draw one graph on a matplotlib axis.

    Args:
        ax: matplotlib Axes.
        image_bgr: (H, W, 3) uint8 BGR or (H, W) grey image.
        points: (N, 2) keypoint positions (x, y).
        graph: Graph over those N points, or None to draw the keypoints alone.
        title: axis title.
    """
    image = image_bgr[..., ::-1] if image_bgr.ndim == 3 else image_bgr
    ax.imshow(image, cmap="gray" if image.ndim == 2 else None)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    size = max(0.5, 6.0 / np.sqrt(max(len(points), 1) / 100))  # smaller dots when dense
    if graph is None:
        ax.scatter(points[:, 0], points[:, 1], s=size, c=KEPT_COLOR, linewidths=0)
    else:
        if graph.num_edges:
            segments = points[graph.edges]  # (E, 2, 2)
            ax.add_collection(
                LineCollection(segments, colors=EDGE_COLOR, linewidths=0.4, alpha=0.8)
            )
        removed = points[graph.removed]
        # white rings: faint filled dots of the dots' size could not be seen on a photograph
        ring = dict(s=4 * size, facecolors="none", edgecolors=REMOVED_COLOR, linewidths=0.6)
        ax.scatter(removed[:, 0], removed[:, 1], **ring)
        kept = points[graph.kept]
        ax.scatter(kept[:, 0], kept[:, 1], s=size, c=KEPT_COLOR, linewidths=0)
    ax.set_xlim(-0.5, image.shape[1] - 0.5)
    ax.set_ylim(image.shape[0] - 0.5, -0.5)
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=9)


def draw_graph(
    image_bgr: np.ndarray,
    points: np.ndarray,
    graph: Graph | None,
    path: str | Path,
    title: str | None = None,
) -> Path:
    """Save one graph drawn over the image to ``path`` (PNG, PDF… by suffix)."""
    h, w = image_bgr.shape[:2]
    fig = Figure(figsize=(8, 8 * h / w))
    ax = fig.add_subplot()
    plot_graph(ax, image_bgr, points, graph, title)
    return _save(fig, path)


def draw_graph_grid(
    image_bgr: np.ndarray,
    points: np.ndarray,
    graphs: dict[str, Graph | None],
    path: str | Path,
    ncols: int = 4,
) -> Path:
    """Save a grid of panels, one per (title → graph) item, in insertion order."""
    h, w = image_bgr.shape[:2]
    nrows = -(-len(graphs) // ncols)
    fig = Figure(figsize=(4 * ncols, 4 * nrows * h / w))
    axes = fig.subplots(nrows, ncols, squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for ax, (title, graph) in zip(axes.ravel(), graphs.items()):
        plot_graph(ax, image_bgr, points, graph, title)
    return _save(fig, path)


def _save(fig: Figure, path: str | Path) -> Path:
    """Write the figure whole or not at all (an interrupted savefig left a cut-off file)."""
    from common.atomic_files import atomic_write
    path = Path(path)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=150))
    return path

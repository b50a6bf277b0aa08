"""The one place a :class:`graph.types.Graph` becomes a DGL graph.

DGL is imported inside the function, so the rest of ``graph/`` works without it.
"""

from __future__ import annotations

import numpy as np
import torch

from .types import Graph


def to_dgl(graph: Graph, device: str | torch.device | None = None):
    """Convert to a ``dgl.DGLGraph`` over the kept vertices.

    Node i of the result is keypoint ``graph.kept[i]``; each undirected edge becomes
    two directed edges; no self loops are added.

    Args:
        graph: Graph with K kept vertices and E edges.
        device: device of the result (default CPU).

    Returns:
        DGLGraph with K nodes and 2E edges.
    """
    import dgl

    local = torch.from_numpy(np.ascontiguousarray(graph.local_edges()))
    src = torch.cat([local[:, 0], local[:, 1]])
    dst = torch.cat([local[:, 1], local[:, 0]])
    g = dgl.graph((src, dst), num_nodes=graph.num_kept, idtype=torch.int64)
    return g if device is None else g.to(device)

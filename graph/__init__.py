"""Keypoint graphs: AGC (paper Sec. 3.1), Delaunay and the Fig. "cgm" builders.

No learnable parameters; DGL is only imported by :func:`to_dgl`.
"""

from .agc import adaptive_graph
from .builders import BUILDERS, CGM_PANELS, build_graph, delaunay_graph
from .to_dgl import to_dgl
from .types import Graph

__all__ = [
    "BUILDERS",
    "CGM_PANELS",
    "Graph",
    "adaptive_graph",
    "build_graph",
    "delaunay_graph",
    "to_dgl",
]

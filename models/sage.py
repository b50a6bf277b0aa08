"""GraphSAGE encoder of the GNN matcher (paper Sec. "GNN Local Spatial Encoder").

Three SAGEConv layers, 256 -> 128 -> 128 -> 256, ReLU between layers and none after the last.
Two interchangeable computations of one layer are provided:

* DGL's ``dgl.nn.SAGEConv`` (the reference uses it; PyPI's DGL is CPU-only), and
* ``sage_conv_torch``: pure torch, the same arithmetic as DGL 2.1's SAGEConv for the 'mean' and
  'gcn' aggregators, reading the same parameters (``fc_neigh.weight``, ``fc_self.weight``,
  ``fc_self.bias`` for 'mean'; ``fc_neigh.weight``, ``bias`` for 'gcn'). It runs on any device.

A state_dict therefore loads into either layer class, and the encoder can switch backend per call.
``dgl`` is imported lazily, so this module imports without it.

Graphs come in as an undirected edge list ``edges`` (E, 2) int64 in local vertex indices 0..K-1,
each edge once (i < j expected, not required). Messages flow both ways; no self-loops are added.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from typing import Optional, Sequence

import torch
from torch import nn

AGGREGATORS = ("mean", "gcn")
BACKENDS = ("auto", "dgl", "torch")


_DGL_IMPORT: dict = {}
# Without a backend named, DGL prints a notice and writes ~/.dgl/config.json at its first import
# (the scripts set this too; a library user importing the Matcher does not).
os.environ.setdefault("DGLBACKEND", "pytorch")


def dgl_available() -> bool:
    """True when ``dgl`` imports (tried once per process).

    A broken install (present but failing to import, e.g. a wheel built for another torch)
    counts as absent: 'auto' then runs the pure-torch SAGE, with one warning saying why.
    """
    if "ok" not in _DGL_IMPORT:
        try:
            import dgl  # noqa: F401
            from dgl.nn import SAGEConv  # noqa: F401
            _DGL_IMPORT["ok"] = True
        except ModuleNotFoundError as exc:
            if exc.name != "dgl":          # dgl is there, one of its own imports is not
                _warn_broken(exc)
            _DGL_IMPORT["ok"] = False
        except Exception as exc:  # noqa: BLE001 - any import failure means "no DGL"
            _warn_broken(exc)
            _DGL_IMPORT["ok"] = False
    return _DGL_IMPORT["ok"]


def _warn_broken(exc: Exception) -> None:
    warnings.warn(f"dgl is installed but does not import ({type(exc).__name__}: {exc}); "
                  "using the pure-torch GraphSAGE", RuntimeWarning, stacklevel=3)


@dataclass(frozen=True)
class DirectedEdges:
    """Both directions of an undirected edge list, ready for scatter-based message passing.

    src, dst: (2E,) int64, message j -> i stored as src=j, dst=i.
    in_degree: (K,) float, number of in-neighbours of each vertex.
    """

    src: torch.Tensor
    dst: torch.Tensor
    in_degree: torch.Tensor
    num_nodes: int

    def to(self, device: torch.device) -> "DirectedEdges":
        return DirectedEdges(self.src.to(device), self.dst.to(device),
                             self.in_degree.to(device), self.num_nodes)


def check_edges(edges: torch.Tensor, num_nodes: int) -> torch.Tensor:
    """Validate an (E, 2) local edge list and return it as int64; raise ValueError if malformed."""
    if edges.ndim != 2 or edges.shape[1] != 2:
        raise ValueError(f"edges must have shape (E, 2), got {tuple(edges.shape)}")
    if edges.dtype.is_floating_point or edges.dtype == torch.bool:
        raise ValueError(f"edges must be an integer tensor, got {edges.dtype}")
    edges = edges.long()
    if edges.numel() and (edges.min() < 0 or edges.max() >= num_nodes):
        raise ValueError(f"edge index out of range for {num_nodes} vertices")
    return edges


def directed_edges(edges: torch.Tensor, num_nodes: int) -> DirectedEdges:
    """Turn an (E, 2) undirected edge list into the (2E,) directed form used by the torch path."""
    edges = check_edges(edges, num_nodes)
    src = torch.cat([edges[:, 0], edges[:, 1]])
    dst = torch.cat([edges[:, 1], edges[:, 0]])
    ones = torch.ones(dst.shape[0], device=edges.device)
    in_degree = torch.zeros(num_nodes, device=edges.device).scatter_add(0, dst, ones)
    return DirectedEdges(src, dst, in_degree, num_nodes)


def to_dgl_graph(edges: torch.Tensor, num_nodes: int):
    """Build a DGL graph (both directions, no self-loops) on the edges' device."""
    import dgl

    edges = check_edges(edges, num_nodes)
    src = torch.cat([edges[:, 0], edges[:, 1]])
    dst = torch.cat([edges[:, 1], edges[:, 0]])
    return dgl.graph((src, dst), num_nodes=num_nodes)


def edges_from_dgl_graph(graph) -> DirectedEdges:
    """Directed edges of a prebuilt DGL graph, taken as they are (one message per edge)."""
    src, dst = graph.edges()
    num_nodes = graph.num_nodes()
    in_degree = graph.in_degrees().to(torch.float32)
    return DirectedEdges(src.long(), dst.long(), in_degree, num_nodes)


def _neighbour_sum(h: torch.Tensor, graph: DirectedEdges) -> torch.Tensor:
    """Sum of in-neighbour rows: (K, C) -> (K, C); vertices without in-edges get zeros."""
    # scatter_add rather than index_add: the same sums, and the op that ONNX export turns into
    # ScatterElements(reduction='add'); the exporter's index_add loses repeated destinations.
    index = graph.dst.unsqueeze(1).expand(-1, h.shape[1])
    return h.new_zeros(graph.num_nodes, h.shape[1]).scatter_add(0, index,
                                                                h.index_select(0, graph.src))


def sage_conv_torch(layer: nn.Module, feat: torch.Tensor, graph: DirectedEdges,
                    aggregator: str) -> torch.Tensor:
    """One SAGEConv layer in pure torch, computing what DGL 2.1's SAGEConv computes.

    layer: a ``TorchSAGEConv`` or ``dgl.nn.SAGEConv`` (only its parameters are read).
    feat: (K, C_in) -> returns (K, C_out).
    'mean': fc_self(h_i) + fc_neigh(mean_{j in N(i)} h_j), fc_self carries the bias.
    'gcn':  fc_neigh((h_i + sum_{j in N(i)} h_j) / (deg_i + 1)) + bias.
    Like DGL, fc_neigh is applied before message passing when C_in > C_out (cheaper, and it fixes
    the floating-point order so both backends agree to rounding).
    """
    c_out, c_in = layer.fc_neigh.weight.shape
    lin_before_mp = c_in > c_out
    h = layer.fc_neigh(feat) if lin_before_mp else feat
    deg = graph.in_degree.to(h.dtype).unsqueeze(1)
    if aggregator == "mean":
        h_neigh = _neighbour_sum(h, graph) / deg.clamp(min=1)
    elif aggregator == "gcn":
        h_neigh = (_neighbour_sum(h, graph) + h) / (deg + 1)
    else:
        raise ValueError(f"aggregator must be one of {AGGREGATORS}, got {aggregator!r}")
    if not lin_before_mp:
        h_neigh = layer.fc_neigh(h_neigh)
    if aggregator == "gcn":
        return h_neigh + layer.bias if layer.bias is not None else h_neigh
    return layer.fc_self(feat) + h_neigh


class TorchSAGEConv(nn.Module):
    """Drop-in parameter twin of ``dgl.nn.SAGEConv`` (mean / gcn aggregators, no dropout).

    Parameter names, shapes and initialisation follow DGL 2.1: xavier-uniform (ReLU gain) on
    fc_neigh / fc_self weights, torch's default Linear init on fc_self.bias, zeros on 'gcn' bias.
    forward(graph: DirectedEdges, feat (K, C_in)) -> (K, C_out), same argument order as DGL.
    """

    def __init__(self, in_feats: int, out_feats: int, aggregator_type: str = "mean",
                 bias: bool = True):
        super().__init__()
        if aggregator_type not in AGGREGATORS:
            raise ValueError(f"aggregator must be one of {AGGREGATORS}, got {aggregator_type!r}")
        self._aggre_type = aggregator_type
        # Registration order as in DGL, so state_dict key order matches too.
        self.fc_neigh = nn.Linear(in_feats, out_feats, bias=False)
        if aggregator_type != "gcn":
            self.fc_self = nn.Linear(in_feats, out_feats, bias=bias)
        elif bias:
            self.bias = nn.Parameter(torch.zeros(out_feats))
        else:
            self.register_buffer("bias", None)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        gain = nn.init.calculate_gain("relu")
        if self._aggre_type != "gcn":
            nn.init.xavier_uniform_(self.fc_self.weight, gain=gain)
        nn.init.xavier_uniform_(self.fc_neigh.weight, gain=gain)

    def forward(self, graph: DirectedEdges, feat: torch.Tensor) -> torch.Tensor:
        return sage_conv_torch(self, feat, graph, self._aggre_type)


def make_sage_conv(in_feats: int, out_feats: int, aggregator: str, use_dgl: bool) -> nn.Module:
    """A DGL SAGEConv when ``use_dgl``, else its pure-torch twin (same state_dict either way)."""
    if use_dgl:
        from dgl.nn import SAGEConv

        return SAGEConv(in_feats, out_feats, aggregator)
    return TorchSAGEConv(in_feats, out_feats, aggregator)


class GraphSAGEEncoder(nn.Module):
    """3-layer GraphSAGE: (K, 256) vertex features -> (K, 256) embeddings.

    dims: layer widths, default (256, 128, 128, 256). aggregator: 'mean' (reference) or 'gcn'
    (the paper's GraphSAGE equation). backend: 'auto' uses DGL when it imports and the features are
    on CPU, else pure torch; 'dgl' / 'torch' force one. Layers are DGL modules when DGL is
    importable at construction (and backend != 'torch'), else ``TorchSAGEConv``.
    """

    def __init__(self, dims: Sequence[int] = (256, 128, 128, 256), aggregator: str = "mean",
                 backend: str = "auto"):
        super().__init__()
        if aggregator not in AGGREGATORS:
            raise ValueError(f"aggregator must be one of {AGGREGATORS}, got {aggregator!r}")
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if backend == "dgl" and not dgl_available():
            raise ImportError("sage backend 'dgl' requested but dgl is not installed or does not import")
        self.aggregator = aggregator
        self.backend = backend
        use_dgl = backend != "torch" and dgl_available()
        self.layers = nn.ModuleList(
            make_sage_conv(a, b, aggregator, use_dgl) for a, b in zip(dims[:-1], dims[1:]))

    def _layers_are_dgl(self) -> bool:
        return not isinstance(self.layers[0], TorchSAGEConv)

    def resolve_backend(self, device: torch.device) -> str:
        """The backend a call on ``device`` will use: 'dgl' or 'torch'."""
        if self.backend == "torch":
            return "torch"
        can_dgl = self._layers_are_dgl() and device.type == "cpu"
        if self.backend == "dgl":
            if not can_dgl:
                raise RuntimeError("sage backend 'dgl' needs DGL layers and CPU tensors "
                                   f"(layers are DGL: {self._layers_are_dgl()}, device: {device})")
            return "dgl"
        return "dgl" if can_dgl else "torch"

    def forward(self, feat: torch.Tensor, edges: Optional[torch.Tensor] = None,
                graph=None) -> torch.Tensor:
        """feat (K, C_in); either ``edges`` (E, 2) local undirected or a prebuilt DGL ``graph``.

        Returns (K, C_out).
        """
        if (edges is None) == (graph is None):
            raise ValueError("pass exactly one of edges or graph")
        num_nodes = feat.shape[0]
        if self.resolve_backend(feat.device) == "dgl":
            g = graph if graph is not None else to_dgl_graph(edges, num_nodes)
            return self._run(feat, lambda layer, h: layer(g, h))
        directed = (edges_from_dgl_graph(graph) if graph is not None
                    else directed_edges(edges, num_nodes)).to(feat.device)
        return self._run(feat, lambda layer, h: sage_conv_torch(layer, h, directed,
                                                                self.aggregator))

    def _run(self, feat: torch.Tensor, apply_layer) -> torch.Tensor:
        h = feat
        for index, layer in enumerate(self.layers):
            h = apply_layer(layer, h)
            if index < len(self.layers) - 1:
                h = torch.relu(h)
        return h

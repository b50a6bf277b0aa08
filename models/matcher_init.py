"""Descriptor-preserving initialisation of the GNN matcher (a listed deviation: the paper names
no initialisation; see docs/DEVIATIONS.md).

After ``descriptor_preserving_init_(model, scale)`` an untrained matcher computes exactly

    Z = log-Sinkhorn( (scale^2 / 8) * cos(d0_i, d1_j)  with dustbin score 1 )

over the unit CAR-HyNet descriptors d (128-D), i.e. it starts as a soft mutual-nearest-neighbour
matcher on the frozen descriptors instead of as a random network that first has to rediscover
them. Why each piece is set the way it is:

* GraphSAGE (mean aggregator, 256 -> 128 -> 128 -> 256 on the tiled descriptor [d, d]): every
  ``fc_neigh`` is 0, so no neighbour term yet. Layer 1 ``fc_self`` = [I_128 | 0] with bias +2:
  unit-vector entries lie in [-1, 1], so d + 2 >= 1 > 0 and the ReLU is the identity. Layer 2
  ``fc_self`` = I, bias 0 (still positive, ReLU still linear). Layer 3 ``fc_self`` = [I; I] with
  bias -2 gives back [d, d]: the encoder returns its input exactly.
* Position encoder: last conv weight and bias 0, so it adds nothing yet.
* Each of the 18 attention layers: last conv of its MLP (weight and bias) 0, so the residual
  update is 0 and every layer starts as the identity (the ReZero / Fixup idea). The other
  weights keep their random initialisation, so the branches can learn once the gate opens.
* ``final_proj`` = scale * I with bias 0: the scores <f0, f1> / sqrt(256) of [d, d] * scale are
  scale^2 * 2 cos / 16 = (scale^2 / 8) cos.
* ``bin_score`` = 1.

Every parameter keeps its shape and name (12,187,617 parameters); only values change. Every
parameter still receives a gradient after the first step (the zeroed gates get one at once).
"""
from __future__ import annotations

import torch
from torch import nn

DEFAULT_SCALE = 10.0   # chosen on the validation images, see docs/DEVIATIONS.md
BIN_SCORE = 1.0
# Shift that keeps the SAGE activations positive (unit-vector entries are >= -1).
RELU_SHIFT = 2.0


def _eye(rows: int, cols: int, like: torch.Tensor) -> torch.Tensor:
    """(rows, cols) matrix with ones on the main diagonal."""
    return torch.eye(rows, cols, dtype=like.dtype, device=like.device)


def _init_sage(sage: nn.Module, input_dim: int) -> None:
    """Make the 3-layer mean-aggregator GraphSAGE return its tiled input [d, ..., d]."""
    layers = list(sage.layers)
    if sage.aggregator != "mean" or len(layers) != 3:
        raise ValueError("the descriptor-preserving init needs 3 'mean' SAGE layers")
    first, middle, last = layers
    c_mid = middle.fc_self.weight.shape[0]
    if first.fc_self.weight.shape[0] != input_dim or c_mid != input_dim:
        raise ValueError(f"SAGE hidden widths must equal the descriptor size {input_dim}")
    for layer in layers:
        nn.init.zeros_(layer.fc_neigh.weight)
    w = first.fc_self.weight
    w.copy_(_eye(*w.shape, w))                        # [I | 0]: picks the first copy of d
    nn.init.constant_(first.fc_self.bias, RELU_SHIFT)
    middle.fc_self.weight.copy_(_eye(c_mid, c_mid, middle.fc_self.weight))
    nn.init.zeros_(middle.fc_self.bias)
    w = last.fc_self.weight                           # (256, 128): [I; I]
    tiles = w.shape[0] // input_dim
    w.copy_(torch.cat([_eye(input_dim, input_dim, w)] * tiles, dim=0))
    nn.init.constant_(last.fc_self.bias, -RELU_SHIFT)


def _zero_last_conv(mlp: nn.Sequential) -> None:
    last = [m for m in mlp if isinstance(m, nn.Conv1d)][-1]
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)


@torch.no_grad()
def descriptor_preserving_init_(model: nn.Module, scale: float = DEFAULT_SCALE,
                                bin_score: float = BIN_SCORE) -> nn.Module:
    """Set ``model`` (a GNNMatcher) in place to the initialisation described above; returns it."""
    cfg = model.config
    if cfg.descriptor_dim % cfg.input_descriptor_dim:
        raise ValueError("descriptor_dim must be a multiple of input_descriptor_dim")
    _init_sage(model.sage, cfg.input_descriptor_dim)
    _zero_last_conv(model.kenc)
    for layer in model.gnn.layers:
        _zero_last_conv(layer.mlp)
    w = model.final_proj.weight                       # (d, d, 1)
    w.copy_(scale * _eye(w.shape[0], w.shape[1], w).unsqueeze(-1))
    nn.init.zeros_(model.final_proj.bias)
    model.bin_score.fill_(bin_score)
    return model


def init_score_factor(config, scale: float) -> float:
    """The factor on cos(d0, d1) in the initial score matrix: scale^2 * tiles / sqrt(d)
    (tiles = d / 128 copies of the descriptor); 12.5 for the default config at scale 10."""
    tiles = config.descriptor_dim // config.input_descriptor_dim
    return scale * scale * tiles / config.descriptor_dim ** 0.5

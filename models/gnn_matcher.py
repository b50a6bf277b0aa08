"""GNN matcher of GIMS (paper Sec. "GNN Based Graph Matching"; reference ``GMatcher``).

Per image: descriptors (duplicated 128 -> 256-D) -> 3-layer GraphSAGE over the AGC graph ->
+ MLP position encoding of the normalised (x, y) -> 9 x (self, cross) attention -> Conv1d
projection. Then scores <f_i, f_j> / sqrt(256), log-space Sinkhorn with a learnable dustbin score,
and mutual-argmax matches. The default configuration has 12,187,617 parameters, as the reference.
"""

from __future__ import annotations

import math
import numbers
import os
from dataclasses import asdict, dataclass, fields
from typing import Any, Dict, Mapping, Optional, Tuple, Union

import torch
from torch import nn

from matching.cli import is_whole_number
from models.attention import AttentionalGNN, conv_mlp
from models.sage import GraphSAGEEncoder
from models.sinkhorn import dustbin_scores, empty_log_assignment, extract_matches, sinkhorn_log
from models.weights import (CheckpointFormatError, WeightsNotFoundError, atomic_torch_save,
                            half_state, load_checkpoint, non_finite_key)

KEYPOINT_NORMALIZATIONS = ("center", "reference")
# What the position encoder reads per keypoint: the paper's (x, y), or (x, y) plus the SIFT
# keypoint's log-size, as LightGlue does for SIFT (docs/DEVIATIONS.md M19).
KEYPOINT_INPUTS = ("xy", "xy_scale")
SCALE_REFERENCE_PX = 8.0     # the size input is log2(size / 8 px): 0 for a mid-sized keypoint
CHECKPOINT_FORMAT = "gims-gnn-matcher"


@dataclass
class GNNMatcherConfig:
    """Matcher hyper-parameters; defaults reproduce the reference architecture."""

    descriptor_dim: int = 256            # width of every stage (the duplicated descriptor)
    input_descriptor_dim: int = 128      # CAR-HyNet output, tiled up to descriptor_dim
    sage_dims: Tuple[int, ...] = (256, 128, 128, 256)
    aggregator: str = "mean"             # 'mean' (reference) | 'gcn' (paper's GraphSAGE eq.)
    sage_backend: str = "auto"           # 'auto' | 'dgl' | 'torch'
    keypoint_encoder: Tuple[int, ...] = (32, 64, 128, 256)
    keypoint_normalization: str = "center"  # 'center' | 'reference' (the reference's bug)
    attention_layers: Tuple[str, ...] = ("self", "cross") * 9
    num_heads: int = 4
    sinkhorn_iterations: int = 100       # used in train mode
    sinkhorn_iterations_eval: int = 20   # used in eval mode
    match_threshold: float = 0.2         # reference training config; its eval scripts use 0.02
    # (slope, from px): keypoint i's dustbin score is bin_score + slope * max(0, log2(s_i /
    # from)) for SIFT size (diameter) s_i, so large, coarsely located keypoints go unmatched
    # more readily. Slope 0 is the paper's one dustbin score (docs/DEVIATIONS.md M18).
    size_dustbin: Tuple[float, float] = (0.0, 8.0)
    # 'xy' (the paper) | 'xy_scale': the position encoder also reads log2(size / 8 px) of each
    # keypoint, a cue for how coarsely SIFT located it (needs sizes{k}; 32 more parameters).
    keypoint_inputs: str = "xy"

    @classmethod
    def from_any(cls, config: Union[None, Mapping[str, Any], "GNNMatcherConfig"]
                 ) -> "GNNMatcherConfig":
        """Accept None, a dict (unknown keys raise) or a config; lists become tuples."""
        if config is None:
            return cls()
        if isinstance(config, cls):
            return cls(**asdict(config))
        known = {f.name for f in fields(cls)}
        unknown = set(config) - known
        if unknown:
            raise ValueError(f"unknown GNNMatcher config keys: {sorted(unknown)}")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in config.items()}
        return cls(**values)

    def to_dict(self) -> Dict[str, Any]:
        """Plain dict of lists / scalars (loadable with torch.load(weights_only=True))."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def normalize_keypoints(keypoints: torch.Tensor, image_size, mode: str = "center"
                        ) -> torch.Tensor:
    """Pixel (x, y) (N, 2) -> normalised (N, 2) for the position encoder.

    'center': (p - size / 2) / (0.7 * max(W, H)), image_size = (W, H).
    'reference': what the reference computes through its shape bug (reference §3.3):
    x' = (x - 1.5) / (0.7 W), y' = (y - W / 2) / (0.7 W). Only for checkpoint parity.
    """
    width, height = (float(s) for s in torch.as_tensor(image_size).reshape(2).tolist())
    if mode == "center":
        center = keypoints.new_tensor([width / 2, height / 2])
        scale = 0.7 * max(width, height)
    elif mode == "reference":
        center = keypoints.new_tensor([1.5, width / 2])
        scale = 0.7 * max(3.0, width)
    else:
        raise ValueError(f"keypoint_normalization must be one of {KEYPOINT_NORMALIZATIONS}")
    return (keypoints - center) / scale


class GNNMatcher(nn.Module):
    """GraphSAGE + attention + Sinkhorn matcher for ONE image pair (no batch dimension).

    forward(data) inputs, per image k in {0, 1} (N = #keypoints of image 0, M of image 1):
        keypoints{k}    (N, 2) float, pixel (x, y) of the graph's kept vertices
        descriptors{k}  (N, 128) float, L2-normalised CAR-HyNet descriptors
        edges{k}        (E, 2) int64, undirected edges in local indices 0..N-1, each once
                        (or graph{k}: a prebuilt DGL graph with both directions)
        image_size{k}   (W, H), tuple or tensor
        sizes{k}        (N,) float, SIFT keypoint sizes in px; needed only when the size
                        dustbin is on (config ``size_dustbin`` slope > 0) or the position
                        encoder reads them (``keypoint_inputs`` 'xy_scale')
    outputs:
        log_assignment    (N+1, M+1) float, Z = log P + log(M+N) (see models/sinkhorn.py)
        matches0          (N,) int64, partner in image 1 or -1
        matches1          (M,) int64, partner in image 0 or -1
        matching_scores0  (N,) float, confidence of the mutual best pair (0 if not mutual)
        matching_scores1  (M,) float
    Fewer than 2 keypoints on either side gives the all-unmatched result (BatchNorm cannot run
    on a single vertex in training); its log_assignment is empty_log_assignment, carrying no
    gradient to any parameter, so a training loop should skip such pairs.
    Sinkhorn runs ``sinkhorn_iterations`` steps in train mode and ``sinkhorn_iterations_eval`` in
    eval mode.
    """

    def __init__(self, config: Union[None, Mapping[str, Any], GNNMatcherConfig] = None):
        super().__init__()
        self.config = cfg = GNNMatcherConfig.from_any(config)
        if cfg.descriptor_dim % cfg.input_descriptor_dim:
            raise ValueError("descriptor_dim must be a multiple of input_descriptor_dim")
        if cfg.sage_dims[0] != cfg.descriptor_dim or cfg.sage_dims[-1] != cfg.descriptor_dim:
            raise ValueError("sage_dims must start and end at descriptor_dim")
        if cfg.keypoint_normalization not in KEYPOINT_NORMALIZATIONS:
            raise ValueError(f"keypoint_normalization must be one of {KEYPOINT_NORMALIZATIONS}")
        check_size_dustbin(cfg.size_dustbin)
        for name in ("sinkhorn_iterations", "sinkhorn_iterations_eval"):
            steps = getattr(cfg, name)
            if not (is_whole_number(steps) and steps >= 1):
                # 0 steps leave the raw scores: every confidence ~1e7, every point "matched"
                raise ValueError(f"{name} must be an integer >= 1, got {steps!r}")
        if not (isinstance(cfg.match_threshold, numbers.Real)
                and 0 <= cfg.match_threshold < 1):
            raise ValueError(f"match_threshold must be a number in [0, 1), got "
                             f"{cfg.match_threshold!r}")
        if cfg.keypoint_inputs not in KEYPOINT_INPUTS:
            raise ValueError(f"keypoint_inputs must be one of {KEYPOINT_INPUTS}, got "
                             f"{cfg.keypoint_inputs!r}")
        d = cfg.descriptor_dim
        self.sage = GraphSAGEEncoder(cfg.sage_dims, cfg.aggregator, cfg.sage_backend)
        self.kenc = conv_mlp([keypoint_input_channels(cfg), *cfg.keypoint_encoder, d])
        self.gnn = AttentionalGNN(d, cfg.attention_layers, cfg.num_heads)
        self.final_proj = nn.Conv1d(d, d, kernel_size=1, bias=True)
        self.bin_score = nn.Parameter(torch.tensor(1.0))

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def sinkhorn_steps(self) -> int:
        return self.config.sinkhorn_iterations if self.training else \
            self.config.sinkhorn_iterations_eval

    def _check_image(self, data: Mapping[str, Any], k: int) -> int:
        for name in (f"keypoints{k}", f"descriptors{k}", f"sizes{k}"):
            _check_float_tensor(name, data.get(name), required=name != f"sizes{k}")
        if f"edges{k}" in data and not torch.is_tensor(data[f"edges{k}"]):
            raise ValueError(f"edges{k} must be a torch tensor, got "
                             f"{type(data[f'edges{k}']).__name__}")
        _check_image_size(f"image_size{k}", data.get(f"image_size{k}"))
        kpts, desc = data[f"keypoints{k}"], data[f"descriptors{k}"]
        if kpts.ndim != 2 or kpts.shape[1] != 2:
            raise ValueError(f"keypoints{k} must be (N, 2), got {tuple(kpts.shape)}")
        expected = (kpts.shape[0], self.config.input_descriptor_dim)
        if tuple(desc.shape) != expected:
            raise ValueError(f"descriptors{k} must be {expected}, got {tuple(desc.shape)}")
        if (f"edges{k}" in data) == (f"graph{k}" in data):
            raise ValueError(f"pass exactly one of edges{k} / graph{k}")
        sizes = data.get(f"sizes{k}")
        if sizes is not None and tuple(sizes.shape) != (kpts.shape[0],):
            raise ValueError(f"sizes{k} must be ({kpts.shape[0]},), got {tuple(sizes.shape)}")
        return kpts.shape[0]

    def _size_bins(self, data: Mapping[str, Any], k: int, size_dustbin: Tuple[float, float]
                   ) -> Optional[torch.Tensor]:
        """(N,) additions to image k's dustbin scores, or None when the size dustbin is off."""
        slope, from_px = size_dustbin
        if slope == 0:
            return None
        sizes = self._sizes(data, k, f"dustbin reads SIFT keypoint sizes (size_dustbin "
                                     f"{slope:g}, {from_px:g})")
        return slope * torch.log2(sizes / from_px).clamp(min=0.0)

    def _sizes(self, data: Mapping[str, Any], k: int, reader: str) -> torch.Tensor:
        """(N,) image k's SIFT sizes (px, at least 1e-6), or ValueError naming ``reader``."""
        sizes = data.get(f"sizes{k}")
        if sizes is None:
            raise ValueError(f"this matcher's {reader}: pass sizes{k}")
        return sizes.to(self.bin_score.dtype).clamp(min=1e-6)

    def encode(self, data: Mapping[str, Any], k: int) -> torch.Tensor:
        """GraphSAGE(descriptors) + posenc(keypoints) for image k -> (1, d, N)."""
        desc = data[f"descriptors{k}"]
        tiled = desc.repeat(1, self.config.descriptor_dim // desc.shape[1])  # [d, d] for 128
        local = self.sage(tiled, edges=data.get(f"edges{k}"), graph=data.get(f"graph{k}"))
        xy = normalize_keypoints(data[f"keypoints{k}"], data[f"image_size{k}"],
                                 self.config.keypoint_normalization)
        if self.config.keypoint_inputs == "xy_scale":
            sizes = self._sizes(data, k, "position encoder reads SIFT keypoint sizes "
                                         "(keypoint_inputs 'xy_scale')")
            log_size = torch.log2(sizes / SCALE_REFERENCE_PX).to(xy.dtype)
            xy = torch.cat([xy, log_size[:, None]], dim=1)
        return local.t().unsqueeze(0) + self.kenc(xy.t().unsqueeze(0))

    def forward(self, data: Mapping[str, Any], match_threshold: Optional[float] = None,
                size_dustbin: Optional[Tuple[float, float]] = None) -> Dict[str, torch.Tensor]:
        """See the class doc; ``match_threshold`` and ``size_dustbin`` override the config's
        for this call."""
        threshold = self.config.match_threshold if match_threshold is None else match_threshold
        if size_dustbin is None:
            size_dustbin = self.config.size_dustbin      # checked when the model was built
        else:
            check_size_dustbin(size_dustbin)
        n, m = self._check_image(data, 0), self._check_image(data, 1)
        data = self._in_model_dtype(data)
        if n < 2 or m < 2:
            return self._unmatched(n, m, data["keypoints0"], threshold)
        desc0, desc1 = self.gnn(self.encode(data, 0), self.encode(data, 1))
        mdesc0 = self.final_proj(desc0)[0].t()
        mdesc1 = self.final_proj(desc1)[0].t()
        del desc0, desc1  # keep only what the (N+1, M+1) stage needs alive
        couplings = dustbin_scores(mdesc0, mdesc1, self.bin_score,
                                   self._size_bins(data, 0, size_dustbin),
                                   self._size_bins(data, 1, size_dustbin))
        log_assignment = sinkhorn_log(couplings, self.sinkhorn_steps())
        return self._result(log_assignment, threshold)

    def _in_model_dtype(self, data: Mapping[str, Any]) -> Mapping[str, Any]:
        """``data`` with its float inputs in the parameters' dtype (numpy's float64 is the
        usual other one; torch would refuse to mix them inside the first layer)."""
        dtype = self.bin_score.dtype
        cast = {key: data[key].to(dtype) for key in FLOAT_INPUTS
                if key in data and data[key] is not None and data[key].dtype != dtype}
        return {**data, **cast} if cast else data

    def _result(self, log_assignment: torch.Tensor, threshold: float) -> Dict[str, torch.Tensor]:
        matches = extract_matches(log_assignment, threshold)
        return {
            "log_assignment": log_assignment,
            "matches0": matches["matches0"],
            "matches1": matches["matches1"],
            "matching_scores0": matches["conf0"],
            "matching_scores1": matches["conf1"],
        }

    def _unmatched(self, n: int, m: int, like: torch.Tensor, threshold: float
                   ) -> Dict[str, torch.Tensor]:
        like = like.to(self.bin_score.dtype)
        return self._result(empty_log_assignment(n, m, like), threshold)


FLOAT_INPUTS = tuple(f"{name}{k}" for k in (0, 1) for name in ("keypoints", "descriptors", "sizes"))


def _check_float_tensor(name: str, value, required: bool = True) -> None:
    """ValueError unless ``value`` is a float tensor of finite values (or absent and optional):
    one NaN would spread through attention and Sinkhorn to every score, leaving no match."""
    if value is None:
        if required:
            raise ValueError(f"{name} is missing")
        return
    if not torch.is_tensor(value):
        raise ValueError(f"{name} must be a torch tensor, got {type(value).__name__}")
    if not value.is_floating_point():
        raise ValueError(f"{name} must be a float tensor, got {value.dtype}")
    if not bool(torch.isfinite(value).all()):
        raise ValueError(f"{name} holds NaN or infinite values")


def _check_image_size(name: str, value) -> None:
    """ValueError unless ``value`` is (W, H), two finite sizes > 0 (a tuple, list or tensor)."""
    try:
        sizes = torch.as_tensor(value, dtype=torch.float64).reshape(-1).tolist()
    except (TypeError, ValueError, RuntimeError):
        sizes = None
    if sizes is None or len(sizes) != 2 or not all(math.isfinite(v) and v > 0 for v in sizes):
        raise ValueError(f"{name} must be (W, H), two sizes > 0, got {value!r}")


def keypoint_input_channels(config: GNNMatcherConfig) -> int:
    """Channels the position encoder reads per keypoint: 2 for (x, y), 3 with the log-size."""
    return 3 if config.keypoint_inputs == "xy_scale" else 2


def widen_keypoint_encoder(state: Dict[str, torch.Tensor], target: Dict[str, torch.Tensor]
                           ) -> Dict[str, torch.Tensor]:
    """``state`` (a matcher's) with its position encoder's first conv widened to ``target``'s
    input channels: an (x, y) matcher loaded into an 'xy_scale' one keeps its (x, y) columns
    and takes the extra column from ``target`` (a fresh model's random init). A start whose
    position encoder ends in zeros (the descriptor-preserving one) still computes what it did;
    the new column gets a gradient once that last layer moves. Anything else is returned as is.
    """
    key = "kenc.0.weight"
    have, want = state.get(key), target.get(key)
    if (have is None or want is None or have.ndim != 3 or have.shape[1] >= want.shape[1]
            or have.shape[0] != want.shape[0] or have.shape[2] != want.shape[2]):
        return state
    widened = dict(state)
    widened[key] = torch.cat([have.to(want.dtype), want[:, have.shape[1]:]], dim=1)
    return widened


def check_size_dustbin(size_dustbin) -> None:
    """Raise ValueError unless ``size_dustbin`` is (slope >= 0, from > 0)."""
    slope, from_px = (float(v) for v in size_dustbin)
    if not (slope >= 0 and from_px > 0):
        raise ValueError(f"size_dustbin needs slope >= 0 and from > 0 px, got "
                         f"({slope:g}, {from_px:g})")


def save_gnn_matcher(model: GNNMatcher, path: Union[str, os.PathLike],
                     extra: Optional[Mapping[str, Any]] = None, half: bool = False) -> None:
    """Write {'config', 'model' (state_dict; fp16 floats if half), 'meta'} to ``path`` atomically.

    ``extra`` is merged into 'meta'; keep it to plain types (str, numbers, lists, dicts) so the
    file stays loadable with torch.load(weights_only=True).
    """
    meta = {"format": CHECKPOINT_FORMAT, "version": 1,
            "num_parameters": model.num_parameters(), **dict(extra or {})}
    state = half_state(model.state_dict()) if half else \
        {k: v.detach().cpu() for k, v in model.state_dict().items()}
    atomic_torch_save({"config": model.config.to_dict(), "model": state, "meta": meta}, path)


def load_matcher_state(model: nn.Module, state: dict, where) -> None:
    """model.load_state_dict(state), strictly; a state that does not fit is one ValueError line
    naming ``where`` (a file), instead of torch's key-by-key report."""
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        raise ValueError(f"{where}: {_state_mismatch(model, state, exc)}") from None


def _state_mismatch(model: nn.Module, state: dict, exc: RuntimeError) -> str:
    """One line for load_state_dict's report, which lists every key on lines of its own (3 kB
    for a part of a file): how many keys are missing or unexpected and the first of each,
    else (all keys there) its first size mismatch."""
    want, have = set(model.state_dict()), set(state)
    missing, unexpected = sorted(want - have), sorted(have - want)
    if missing or unexpected:
        return (f"not a complete GNN matcher for its config ({len(missing)} missing keys, "
                f"first {missing[:1]}; {len(unexpected)} unexpected, first {unexpected[:1]})")
    lines = str(exc).splitlines() or [""]
    detail = " ".join(lines[min(1, len(lines) - 1)].split())[:160]   # the line after the heading
    return f"weights do not fit its config ({detail})"


MATCHER_ENTRIES = {"config": dict, "meta": dict, "ema": (dict, type(None))}


def check_matcher_entries(ckpt: Mapping, path, entries=tuple(MATCHER_ENTRIES)) -> None:
    """CheckpointFormatError naming ``path`` when one of ``entries`` of a matcher file is not
    what save_gnn_matcher writes (a None config built the default matcher, threshold 0.2,
    not the file's; a None meta or a tensor ema gave tracebacks)."""
    for key in entries:
        if key in ckpt and not isinstance(ckpt[key], MATCHER_ENTRIES[key]):
            raise CheckpointFormatError(f"{path}: not a GNN matcher weight file ('{key}' is a "
                                        f"{type(ckpt[key]).__name__})")


def load_gnn_matcher(path: Union[str, os.PathLike], device: Union[str, torch.device] = "cpu",
                     trust_checkpoint: bool = False) -> GNNMatcher:
    """Rebuild a matcher from ``save_gnn_matcher`` output, in eval mode on ``device``.

    Uses the checkpoint's 'ema' weights when present and not None, else 'model'; loads strictly
    with torch.load(weights_only=True). The checkpoint's 'meta' is attached as ``model.meta``.
    A file without 'config' is taken for the authors' GMatcher checkpoint and converted
    (models/reference_checkpoints.py: meta['format'] == 'reference'); ``trust_checkpoint``
    allows a full unpickle of a file the safe loader refuses.
    Raises WeightsNotFoundError when the file does not exist, ValueError when it cannot be read.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise WeightsNotFoundError(
            f"GNN matcher weights not found: {path!r}. Train them with train.py or place the "
            "checkpoint there (a dict with 'config', 'model' and 'meta').")
    ckpt = load_checkpoint(path, "cpu", trust_checkpoint)
    if not (isinstance(ckpt, dict) and "config" in ckpt):
        from models.reference_checkpoints import load_reference_matcher
        return load_reference_matcher(ckpt, path).to(device).eval()
    check_matcher_entries(ckpt, path)
    try:
        model = GNNMatcher(ckpt["config"])
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{path}: {exc}") from None
    state = ckpt.get("ema") or ckpt.get("model")
    if not isinstance(state, dict):
        raise ValueError(f"{path}: not a GNN matcher weight file (no 'model' state_dict)")
    load_matcher_state(model, state, path)
    broken = non_finite_key(model.state_dict())
    if broken is not None:
        raise ValueError(f"{path}: key {broken} holds NaN or infinite values")
    model.meta = dict(ckpt.get("meta", {}))
    model.meta.update(source=path, weights=f"GNN matcher {path} (this project's format)")
    return model.to(device).eval()


def load_gnn_matcher_dir(weights_dir: Union[None, str, os.PathLike] = None,
                         device: Union[str, torch.device] = "cpu",
                         trust_checkpoint: bool = False) -> GNNMatcher:
    """The matcher of a weights folder: this project's gims_matcher.pt, else the authors'
    gims_minloss_L.pt (models/weights.py:resolve_weight_file)."""
    from models.weights import resolve_weight_file
    found = resolve_weight_file("gnn", weights_dir)
    model = load_gnn_matcher(found.path, device, trust_checkpoint)
    if found.ignored:
        model.meta["ignored"] = str(found.ignored)
    return model

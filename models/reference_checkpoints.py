"""The authors' released checkpoints, converted at load time (and only here).

Two files are published with the GIMS reference code (the user downloads them; this project
never does):

* ``gims_minloss_L.pt``: the GMatcher training checkpoint, a dict {'epoch', 'iter', 'ema',
  'ema_updates', 'model', 'optimizer', ...}. Weights: 'ema' when it is not None, else 'model',
  else the object itself as a bare state_dict (the reference's own order of preference).
* ``car_hynet.pth``: a bare CAR_HyNet state_dict.

Layouts: ``../shared/docs/reference-checkpoints.md``. What differs from this project, and so is
converted here:

====================================================  =============================================
authors' key (shape)                                  this project
====================================================  =============================================
``kenc.encoder.{j}.*``                                ``kenc.{j}.*`` (same shapes)
``gnn_encoder.layers.{i}.fc_neigh.weight`` / ...      ``sage.layers.{i}.*`` (same inner names)
DGL 0.6-0.9 SAGEConv: ``...layers.{i}.bias``          ``sage.layers.{i}.fc_self.bias``
DGL <= 0.5: ``fc_self.bias`` + ``fc_neigh.bias``      ``fc_self.bias`` = their sum
``module.`` / ``gmodel.`` on every key                stripped
====================================================  =============================================

Everything else is already identical and is checked, not converted: ``bin_score`` is a 0-dim
parameter on both sides; the attention projections use the same interleaved head layout
(channel c -> head c % 4, models/attention.py), so no permutation is needed; CAR-HyNet's 136 keys
have the same names and shapes (4-D FRN/TLU parameters, (1,) FRN ``eps`` buffers, the affine-free
``layer7.2``), and both networks take BGR patches in [0, 1].

Loading is strict: a missing, unexpected or mis-shaped key is a one-line ``CheckpointFormatError``
naming the key (in the file's own spelling), never a partially loaded model.

The behaviour the authors' matcher was trained and evaluated with travels with it: the loaded
GNNMatcher gets ``REFERENCE_MATCHER_CONFIG`` (the reference's keypoint-normalisation quirk, its
evaluation Sinkhorn iterations and match threshold) and ``meta['format'] == 'reference'``.
"""
from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Any, Mapping

import torch

from models.weights import CheckpointFormatError, non_finite_key

FORMAT_REFERENCE = "reference"
FORMAT_PROJECT = "project"
PROJECT_FORMAT_NOTE = "this project's format"

# The reference's evaluation scripts (eval_homography.py / eval_matches.py): keypoint
# normalisation with its shape quirk, Sinkhorn 100 (training) / 20 (evaluation), threshold 0.02.
REFERENCE_MATCHER_CONFIG = dict(keypoint_normalization="reference", sinkhorn_iterations=100,
                                sinkhorn_iterations_eval=20, match_threshold=0.02)
# Its evaluation AGC radius r / percentile p / min size m = the paper's beta / alpha / theta.
# They equal MatchOptions' defaults, so nothing needs switching; runs print them.
REFERENCE_AGC = dict(beta=15.0, alpha=2.0, theta=7)

WRAPPER_PREFIXES = ("module.", "gmodel.")  # DDP / DataParallel, and the reference's Matching
MATCHER_RENAMES = (("kenc.encoder.", "kenc."), ("gnn_encoder.layers.", "sage.layers."))
MATCHER_SAME = ("bin_score", "gnn.layers.", "final_proj.")


# --- containers --------------------------------------------------------------------------------
def _is_state_dict(obj: Any) -> bool:
    return isinstance(obj, Mapping) and bool(obj) and all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items())


def select_matcher_state(ckpt: Any, path) -> tuple[Mapping[str, torch.Tensor], str]:
    """(state_dict, entry) of a GMatcher checkpoint: 'ema' if not None, else 'model', else bare."""
    if isinstance(ckpt, Mapping):
        for entry in ("ema", "model"):
            if ckpt.get(entry) is not None:
                if not _is_state_dict(ckpt[entry]):
                    raise CheckpointFormatError(
                        f"{path}: entry '{entry}' is not a state_dict of tensors")
                return ckpt[entry], entry
        if _is_state_dict(ckpt):
            return ckpt, "state_dict"
        keys = ", ".join(sorted(map(str, ckpt))[:8])
        raise CheckpointFormatError(
            f"{path}: not a GMatcher checkpoint (no 'ema', 'model' or bare state_dict; "
            f"top-level keys: {keys})")
    raise CheckpointFormatError(f"{path}: not a checkpoint dict ({type(ckpt).__name__})")


def strip_wrapper_prefix(state: Mapping[str, torch.Tensor]) -> tuple[dict, list[str]]:
    """Remove ``module.`` / ``gmodel.`` when EVERY key carries it (never per key)."""
    state, stripped = dict(state), []
    changed = True
    while changed:
        changed = False
        for prefix in WRAPPER_PREFIXES:
            if state and all(k.startswith(prefix) for k in state):
                state = {k[len(prefix):]: v for k, v in state.items()}
                stripped.append(prefix)
                changed = True
    return state, stripped


def is_reference_matcher_state(state: Mapping[str, torch.Tensor]) -> bool:
    """True for a state_dict in the authors' GMatcher names (after prefix stripping)."""
    return any(k.startswith(("kenc.encoder.", "gnn_encoder.")) for k in state)


# --- key conversion ----------------------------------------------------------------------------
def _rename_matcher_key(key: str) -> str | None:
    for old, new in MATCHER_RENAMES:
        if key.startswith(old):
            return new + key[len(old):]
    if key.startswith(MATCHER_SAME):
        return key
    return None


def _convert_old_sage_biases(state: dict, notes: list[str]) -> dict:
    """Older DGL SAGEConv spellings -> DGL 1.x's (fc_neigh.weight, fc_self.weight, fc_self.bias).

    DGL 0.6-0.9 keeps the bias on the layer itself (``bias``); DGL <= 0.5 gives both Linears a
    bias, which add up since output = fc_self(h) + fc_neigh(mean h). The maths is the same.
    """
    layers = sorted({".".join(k.split(".")[:3]) for k in state
                     if k.startswith("gnn_encoder.layers.")})
    for layer in layers:
        own, self_b, neigh_b = f"{layer}.bias", f"{layer}.fc_self.bias", f"{layer}.fc_neigh.bias"
        if own in state and self_b not in state and neigh_b not in state:
            state[self_b] = state.pop(own)                       # DGL 0.6-0.9
            notes.append("DGL 0.6-0.9 SAGEConv names converted")
        elif neigh_b in state and self_b in state and own not in state:
            neigh, mine = state.pop(neigh_b), state[self_b]      # DGL <= 0.5
            if not isinstance(neigh, torch.Tensor) or neigh.shape != mine.shape:
                raise CheckpointFormatError(
                    f"key {neigh_b} has shape {tuple(getattr(neigh, 'shape', ()))}, expected "
                    f"{tuple(mine.shape)} (that of {self_b})")
            state[self_b] = mine + neigh
            notes.append("DGL <= 0.5 SAGEConv names converted")
    return state


def convert_matcher_state(state: Mapping[str, torch.Tensor], path="the file"
                          ) -> tuple[dict, dict, list[str]]:
    """The authors' GMatcher state_dict -> (ours, ours-name -> their-name, notes).

    Unknown top-level names raise; shapes are checked later against the model
    (``check_state``).
    """
    state, stripped = strip_wrapper_prefix(state)
    if not is_reference_matcher_state(state) and any(k.startswith("sage.") for k in state):
        raise CheckpointFormatError(
            f"{path}: a matcher state_dict in this project's names but without its 'config' "
            "(a training checkpoint?): write a weight file with train.py --export_only")
    notes = [f"'{p}' prefix stripped" for p in stripped]
    state = _convert_old_sage_biases(state, notes)
    out, source = {}, {}
    for key, value in state.items():
        new = _rename_matcher_key(key)
        if new is None:
            raise CheckpointFormatError(f"unexpected key {key} in the GMatcher state_dict")
        out[new], source[new] = value, key
    return out, source, sorted(set(notes), key=notes.index)


def check_state(state: Mapping[str, Any], expected: Mapping[str, torch.Tensor], what: str,
                source: Mapping[str, str] | None = None, path=None) -> dict:
    """Strict key/shape check of ``state`` against ``expected`` (a model's state_dict), and
    no NaN or infinite value (an fp16 export can overflow; such a network matches nothing).

    Returns the state with floating tensors in the model's dtype (fp32). Raises
    CheckpointFormatError naming ``path`` (a folder holds two networks) and the first
    offending key; ``source`` maps our names to the file's, so that a message uses the
    spelling the user finds in their file.
    """
    source = dict(source or {})
    at = f"{path}: " if path is not None else ""

    def name(key: str) -> str:                          # the file's spelling of a key
        return source.get(key, key)

    for key in state:
        if key not in expected:
            raise CheckpointFormatError(f"{at}unexpected key {name(key)} in the {what} state_dict")
    for key in expected:
        if key not in state:
            theirs = _their_name(key) if source else key
            raise CheckpointFormatError(f"{at}missing key {theirs} in the {what} state_dict")
    out = OrderedDict()
    for key, want in expected.items():
        value = state[key]
        if not isinstance(value, torch.Tensor):
            raise CheckpointFormatError(
                f"{at}key {name(key)} holds a {type(value).__name__}, not a tensor")
        if tuple(value.shape) != tuple(want.shape):
            raise CheckpointFormatError(
                f"{at}key {name(key)} has shape {tuple(value.shape)}, expected {tuple(want.shape)}")
        both_float = value.is_floating_point() and want.is_floating_point()
        out[key] = value.to(want.dtype) if both_float else value
    broken = non_finite_key(out)
    if broken is not None:
        raise CheckpointFormatError(f"{at}key {name(broken)} holds NaN or infinite values")
    return out


def _their_name(ours: str) -> str:
    """Our matcher key in the authors' spelling (for 'missing key' messages)."""
    for old, new in MATCHER_RENAMES:
        if ours.startswith(new):
            return old + ours[len(new):]
    return ours


# --- networks ----------------------------------------------------------------------------------
def reference_matcher_config():
    """GNNMatcherConfig of the authors' GMatcher (default architecture + their eval settings)."""
    from models.gnn_matcher import GNNMatcherConfig
    return GNNMatcherConfig(**REFERENCE_MATCHER_CONFIG)


def load_reference_matcher(ckpt: Any, path):
    """GNNMatcher (CPU, eval mode) from an already read authors' checkpoint object.

    ``model.meta``: format 'reference', source, entry ('ema' | 'model' | 'state_dict'), the
    conversions applied, epoch / iter when present, and 'weights' (a one-line description).
    """
    from models.gnn_matcher import GNNMatcher
    raw, entry = select_matcher_state(ckpt, path)
    state, source, notes = convert_matcher_state(raw, path)
    model = GNNMatcher(reference_matcher_config())
    model.load_state_dict(check_state(state, model.state_dict(), "GMatcher", source, path))
    meta = {"format": FORMAT_REFERENCE, "source": str(path), "entry": entry,
            "conversions": notes}
    if isinstance(ckpt, Mapping):
        meta.update({k: ckpt[k] for k in ("epoch", "iter") if isinstance(ckpt.get(k), int)})
    meta["weights"] = f"authors' GMatcher checkpoint {path} ({', '.join([entry, *notes])})"
    model.meta = meta
    return model.eval()


def carhynet_state(ckpt: Any, path) -> tuple[dict, str, list[str]]:
    """(state_dict, format, notes) of a CAR-HyNet file: the authors' bare state_dict, or this
    project's {'model': state_dict (fp16), 'meta': ...} (a training checkpoint has 'model' too,
    and with --ema the weight average 'ema', which validation scored: taken first, as the
    matcher's loaders do).
    """
    notes = []
    if _is_state_dict(ckpt):
        fmt, state = FORMAT_REFERENCE, ckpt
    elif isinstance(ckpt, Mapping) and _is_state_dict(ckpt.get("model")):
        fmt, state = FORMAT_PROJECT, ckpt["model"]
        if _is_state_dict(ckpt.get("ema")):
            state = ckpt["ema"]
            notes.append("its weight average 'ema'")
    else:
        raise CheckpointFormatError(
            f"{path}: not a CAR-HyNet weight file (neither a state_dict nor a dict with 'model')")
    state, stripped = strip_wrapper_prefix(state)
    return state, fmt, notes + [f"'{p}' prefix stripped" for p in stripped]


def _carhynet_description(path, fmt: str, notes: list[str]) -> str:
    if fmt == FORMAT_REFERENCE:
        return f"authors' CAR-HyNet state_dict {path}" + (f" ({', '.join(notes)})" if notes else "")
    return f"CAR-HyNet {path} ({', '.join([*notes, PROJECT_FORMAT_NOTE])})"


def load_carhynet_file(path, ckpt: Any):
    """CARHyNet (CPU, fp32, eval mode) from an already read file object, strictly.

    The authors' 136 keys and shapes are this project's, so nothing is renamed; the input
    convention is the same too (BGR patches in [0, 1], features/patches.py).
    """
    from models.carhynet import CARHyNet
    state, fmt, notes = carhynet_state(ckpt, path)
    model = CARHyNet()
    model.load_state_dict(check_state(state, model.state_dict(), "CAR-HyNet", path=path))
    model.meta = {"format": fmt, "source": str(path), "conversions": notes,
                  "weights": _carhynet_description(path, fmt, notes)}
    return model.eval()


# --- what a run prints -------------------------------------------------------------------------
def reference_settings_line(match_threshold: float | None, beta: float, alpha: float,
                            theta: int) -> str:
    """One line: the authors' evaluation settings this run uses, and any the user changed."""
    ref = REFERENCE_MATCHER_CONFIG
    parts = [f"keypoint normalisation '{ref['keypoint_normalization']}'",
             f"Sinkhorn {ref['sinkhorn_iterations_eval']} iterations"]
    if match_threshold is None or float(match_threshold) == ref["match_threshold"]:
        parts.append(f"match threshold {ref['match_threshold']:g}")
    else:
        parts.append(f"match threshold {float(match_threshold):g} (yours; the authors' "
                     f"{ref['match_threshold']:g})")
    agc = (float(beta), float(alpha), int(theta))
    want = (REFERENCE_AGC["beta"], REFERENCE_AGC["alpha"], REFERENCE_AGC["theta"])
    text = "AGC β/α/θ {:g}/{:g}/{}".format(*agc)
    if agc != want:
        text += " (yours; the authors' {:g}/{:g}/{})".format(*want)
    return "authors' matcher settings: " + ", ".join(parts + [text])


def weights_lines(carhynet=None, gnn=None, match_threshold: float | None = None,
                  beta: float = REFERENCE_AGC["beta"], alpha: float = REFERENCE_AGC["alpha"],
                  theta: int = REFERENCE_AGC["theta"]) -> list[str]:
    """What a CLI prints about the loaded networks (networks built in code print nothing).

    One 'weights:' line per network loaded from a file; for the authors' matcher one line of
    the settings that switched with it; a notice when the folder also held the other format's
    file, one when the two networks come from different formats, and a warning when this
    project's matcher was trained on another car_hynet.pt (``models.weights.pairing_warning``).
    """
    lines, authors = [], {}
    for label, net in (("carhynet", carhynet), ("gnn", gnn)):
        meta = getattr(net, "meta", None) or {}
        if "weights" not in meta:
            continue
        lines.append(f"weights: {meta['weights']}")
        authors[label] = meta.get("format") == FORMAT_REFERENCE
        if meta.get("ignored"):
            lines.append(f"notice: {meta['ignored']} is ignored: the folder also holds this "
                         "project's own file, which comes first (put the authors' files in a "
                         "folder of their own to run them)")
    if authors.get("gnn"):
        lines.append(reference_settings_line(match_threshold, beta, alpha, theta))
    if len(authors) == 2 and len(set(authors.values())) == 2:
        lines.append("notice: the matcher and CAR-HyNet come from different sources; the "
                     "authors' matcher was trained on the authors' CAR-HyNet descriptors")
    from models.weights import pairing_warning
    mismatch = pairing_warning(carhynet, gnn)
    if mismatch:
        lines.append(f"warning: {mismatch}")
    return lines


# --- train.py --init ---------------------------------------------------------------------------
def init_state(ckpt: Any, path, model_name: str) -> tuple[dict, dict, str | None, str]:
    """(state in our names, our-name -> file-name map, keypoint normalisation of the source or
    None, description) of anything ``train.py --init`` accepts: this project's weight file or
    training checkpoint, or the authors' GMatcher checkpoint / CAR-HyNet state_dict."""
    if model_name == "carhynet":
        state, fmt, notes = carhynet_state(ckpt, path)
        return state, {}, None, _carhynet_description(path, fmt, notes)
    if isinstance(ckpt, Mapping) and "config" in ckpt and _is_state_dict(ckpt.get("model")):
        from models.gnn_matcher import check_matcher_entries
        check_matcher_entries(ckpt, path, ("config", "ema"))    # --init reads no meta
        norm = dict(ckpt["config"]).get("keypoint_normalization")   # this project's weight file
        return dict(ckpt.get("ema") or ckpt["model"]), {}, norm, f"GNN matcher {path}"
    raw, entry = select_matcher_state(ckpt, path)
    stripped, _ = strip_wrapper_prefix(raw)
    if is_reference_matcher_state(stripped):
        state, source, notes = convert_matcher_state(raw, path)
        return (state, source, REFERENCE_MATCHER_CONFIG["keypoint_normalization"],
                f"authors' GMatcher checkpoint {path} ({', '.join([entry, *notes])})")
    recorded = ckpt.get("args") if isinstance(ckpt, Mapping) else None
    norm = recorded.get("keypoint_normalization") if isinstance(recorded, Mapping) else None
    return stripped, {}, norm, f"training checkpoint {path}"


def continues_descriptor_start(path, trust_checkpoint: bool = False) -> bool:
    """Whether a matcher ``--init`` file descends from this project's descriptor-preserving
    start, so that train.py gives it that start's optimiser (docs/DEVIATIONS.md M15): this
    project's weight files and training checkpoints do, unless their run recorded
    ``--matcher_init random``; the authors' GMatcher checkpoint (trained from random by their
    recipe) does not. A file that cannot be read counts as this project's: the --init load
    then says what is wrong with it."""
    from models.weights import load_checkpoint
    try:
        ckpt = load_checkpoint(Path(path), "cpu", trust_checkpoint)
        if isinstance(ckpt, Mapping) and "config" in ckpt and _is_state_dict(ckpt.get("model")):
            return True                                   # this project's weight file
        raw, _ = select_matcher_state(ckpt, path)
    except Exception:  # noqa: BLE001 - any unreadable file: load_init_weights reports it
        return True
    if is_reference_matcher_state(strip_wrapper_prefix(raw)[0]):
        return False
    recorded = ckpt.get("args") if isinstance(ckpt, Mapping) else None
    return not (isinstance(recorded, Mapping) and recorded.get("matcher_init") == "random")


def read_init_file(path, trust_checkpoint: bool = False) -> Any:
    """The object in an --init file (weights_only=True unless ``trust_checkpoint``)."""
    from models.weights import load_checkpoint
    path = Path(path)
    if not path.is_file():
        raise CheckpointFormatError(f"--init: no file at {path}")
    return load_checkpoint(path, "cpu", trust_checkpoint)


def load_init_weights(model, path, model_name: str, args, ckpt: Any = None) -> str:
    """Load ``path`` into ``model`` strictly (train.py --init); returns a line to print.

    ``ckpt``: the file's object when the caller has read it already (``read_init_file``).
    Reads with weights_only=True unless ``args.trust_checkpoint``. For the matcher, the source's
    keypoint normalisation (the authors': 'reference') becomes ``args.keypoint_normalization``
    unless that was given, so the run's checkpoints record it (``apply_keypoint_normalization``).
    """
    path = Path(path)
    if ckpt is None:
        ckpt = read_init_file(path, getattr(args, "trust_checkpoint", False))
    state, source, norm, description = init_state(ckpt, path, model_name)
    what = "CAR-HyNet" if model_name == "carhynet" else "GNN matcher"
    if model_name != "carhynet":
        from models.gnn_matcher import widen_keypoint_encoder
        state = widen_keypoint_encoder(state, model.state_dict())   # (x, y) start -> xy_scale
    model.load_state_dict(check_state(state, model.state_dict(), what, source, path))
    line = f"init: {description}"
    if model_name != "carhynet":
        if getattr(args, "keypoint_normalization", None) is None and norm:
            args.keypoint_normalization = norm
        apply_keypoint_normalization(model, args)
        line += f"; keypoint normalisation '{model.config.keypoint_normalization}'"
    return line


def apply_keypoint_normalization(model, args, recorded: Mapping | None = None) -> None:
    """Matcher only: --keypoint_normalization, else what the run recorded (its checkpoint's
    args, for --resume and export), else leave the model's config as built."""
    config = getattr(model, "config", None)
    if not hasattr(config, "keypoint_normalization"):
        return
    value = getattr(args, "keypoint_normalization", None)
    if value is None and recorded:
        value = recorded.get("keypoint_normalization")
    if value in (None, "None", ""):               # args.json stores str(None)
        return
    from models.gnn_matcher import KEYPOINT_NORMALIZATIONS
    if value not in KEYPOINT_NORMALIZATIONS:
        raise CheckpointFormatError(
            f"keypoint normalisation {value!r} is not one of {KEYPOINT_NORMALIZATIONS}")
    config.keypoint_normalization = value
    if hasattr(args, "keypoint_normalization"):
        args.keypoint_normalization = value

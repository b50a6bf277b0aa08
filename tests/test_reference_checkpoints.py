"""The authors' released checkpoints through --weights, the Python API and train.py --init.

No real files exist here. ``write_authors_files`` writes gims_minloss_L.pt and car_hynet.pth in
exactly the layouts of ../shared/docs/reference-checkpoints.md (keys, order, shapes, dtypes and
containers), with seeded random values. The tests then compare what this project computes from
them with ``authors_gmatcher`` / ``authors_carhynet``: short, independent re-statements of the
authors' forward computation, written from that document, where conventions matter (the
interleaved attention heads, the keypoint-normalisation quirk, DGL's SAGEConv names, 4-D
FRN/TLU parameters, the affine-free final BatchNorm, BGR input).
"""
import json
import math
import os
from collections import OrderedDict

import cv2
import numpy as np
import pytest
import torch
from torch.nn import functional as F

import evaluate
import match
import train
from models.carhynet import CARHyNet
from models.gnn_matcher import GNNMatcher, load_gnn_matcher, load_gnn_matcher_dir, save_gnn_matcher
from models.reference_checkpoints import load_reference_matcher, weights_lines
from models.weights import (CheckpointFormatError, UntrustedCheckpointError, load_carhynet,
                            load_checkpoint, resolve_weight_file, save_carhynet)

MATCHER, CARHYNET = "gims_minloss_L.pt", "car_hynet.pth"
BUFFERS = ("running_mean", "running_var", "num_batches_tracked")


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Small tensors on a shared 2-core box: one intra-op thread avoids oversubscription."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


# --- the authors' layouts ----------------------------------------------------------------------
class _Filler:
    """Seeded random values in the authors' shapes; scaled so 18 layers stay finite."""

    def __init__(self, seed: int):
        self.gen, self.state = torch.Generator().manual_seed(seed), OrderedDict()

    def randn(self, *shape) -> torch.Tensor:
        return torch.randn(*shape, generator=self.gen)

    def weight(self, key, shape, fan_in, gain=1.0):
        self.state[key] = gain * self.randn(*shape) / math.sqrt(fan_in)

    def bias(self, key, shape):
        self.state[key] = 0.1 * self.randn(*shape)

    def batch_norm(self, prefix, c, affine=True):
        if affine:
            self.state[f"{prefix}.weight"] = 1 + 0.1 * self.randn(c)
            self.state[f"{prefix}.bias"] = 0.1 * self.randn(c)
        self.state[f"{prefix}.running_mean"] = 0.1 * self.randn(c)
        self.state[f"{prefix}.running_var"] = 0.5 + torch.rand(c, generator=self.gen)  # > 0
        self.state[f"{prefix}.num_batches_tracked"] = torch.tensor(1200, dtype=torch.int64)


def authors_gmatcher_state(seed: int = 0) -> OrderedDict:
    """GMatcher's 348 keys in state_dict order (reference-checkpoints.md §3)."""
    f = _Filler(seed)

    def conv1d(prefix, cout, cin, gain=1.0):            # 1x1 Conv1d: weight (out, in, 1)
        f.weight(f"{prefix}.weight", (cout, cin, 1), cin, gain)
        f.bias(f"{prefix}.bias", (cout,))

    f.state["bin_score"] = torch.tensor(1.0) + 0.1 * f.randn(())      # 0-dim, position 0
    widths = [2, 32, 64, 128, 256]
    for j, (cin, cout) in enumerate(zip(widths[:-1], widths[1:])):    # gaps = ReLUs
        conv1d(f"kenc.encoder.{3 * j}", cout, cin)
        f.batch_norm(f"kenc.encoder.{3 * j + 1}", cout)
    conv1d("kenc.encoder.12", 256, 256)
    for i in range(18):
        p = f"gnn.layers.{i}"
        for name in ("merge", "proj.0", "proj.1", "proj.2"):        # merge is registered first
            conv1d(f"{p}.attn.{name}", 256, 256)
        conv1d(f"{p}.mlp.0", 512, 512)
        f.batch_norm(f"{p}.mlp.1", 512)
        # A small residual branch keeps 18 layers' scores in a realistic range (|Z| < 10).
        conv1d(f"{p}.mlp.3", 256, 512, gain=0.3)
    for i, (cin, cout) in enumerate([(256, 128), (128, 128), (128, 256)]):   # DGL 1.1.2 names
        p = f"gnn_encoder.layers.{i}"
        f.weight(f"{p}.fc_neigh.weight", (cout, cin), cin)
        f.weight(f"{p}.fc_self.weight", (cout, cin), cin)
        f.bias(f"{p}.fc_self.bias", (cout,))
    conv1d("final_proj", 256, 256)
    return f.state


def authors_carhynet_state(seed: int = 1) -> OrderedDict:
    """CAR_HyNet's 136 keys in state_dict order (reference-checkpoints.md §4)."""
    f = _Filler(seed)

    def conv(prefix, cout, cin, k, bias=True, groups=1):
        f.weight(f"{prefix}.weight", (cout, cin // groups, k, k), cin // groups * k * k)
        if bias:
            f.bias(f"{prefix}.bias", (cout,))

    def frn(prefix, c):                                 # 4-D gamma / beta, (1,) eps buffer
        f.state[f"{prefix}.weight"] = (1 + 0.1 * f.randn(c)).view(1, c, 1, 1)
        f.state[f"{prefix}.bias"] = (0.1 * f.randn(c)).view(1, c, 1, 1)
        f.state[f"{prefix}.eps"] = torch.tensor([1e-6])

    def tlu(prefix, c):
        f.state[f"{prefix}.tau"] = (-1 + 0.1 * f.randn(c)).view(1, c, 1, 1)

    def coord_att(prefix, c):
        conv(f"{prefix}.conv1", 8, c, 1)
        f.batch_norm(f"{prefix}.bn1", 8)
        conv(f"{prefix}.conv_h", c, 8, 1)
        conv(f"{prefix}.conv_w", c, 8, 1)

    def sandglass(prefix, c):
        conv(f"{prefix}.conv.0.0", c, c, 3, bias=False, groups=c)
        f.batch_norm(f"{prefix}.conv.0.1", c)
        coord_att(f"{prefix}.conv.1", c)
        conv(f"{prefix}.conv.2", 16, c, 1, bias=False)
        f.batch_norm(f"{prefix}.conv.3", 16)
        conv(f"{prefix}.conv.4.0", c, 16, 1, bias=False)
        f.batch_norm(f"{prefix}.conv.4.1", c)
        conv(f"{prefix}.conv.5", c, c, 3, bias=False, groups=c)
        f.batch_norm(f"{prefix}.conv.6", c)

    frn("layer1.0", 3), tlu("layer1.1", 3), conv("layer1.2", 32, 3, 3), frn("layer1.3", 32)
    coord_att("layer1.4", 32), tlu("layer1.5", 32)
    conv("layer2.0", 32, 32, 3), frn("layer2.1", 32), coord_att("layer2.2", 32)
    tlu("layer2.3", 32)
    sandglass("layer2_5", 32)
    for name, cout, cin in (("layer3", 64, 32), ("layer4", 64, 64)):
        conv(f"{name}.0", cout, cin, 3), frn(f"{name}.1", cout), tlu(f"{name}.2", cout)
    sandglass("layer4_5", 64)
    for name, cout, cin in (("layer5", 128, 64), ("layer6", 128, 128)):
        conv(f"{name}.0", cout, cin, 3), frn(f"{name}.1", cout), tlu(f"{name}.2", cout)
    conv("layer7.1", 128, 128, 8, bias=False)
    f.batch_norm("layer7.2", 128, affine=False)        # no weight / bias keys
    return f.state


def optimizer_layout(numpy_lr: bool = False) -> dict:
    """Adam's state_dict shape (§2.1). Its 'state' (per-parameter moments) is left empty: the
    loader never reads it. ``numpy_lr``: the warm-up epoch writes NumPy float64 learning rates,
    which the safe loader refuses."""
    lr = np.float64(1e-4) if numpy_lr else 1e-4
    groups = [(range(0, 23), 0.0), (range(23, 143), 5e-4), (range(143, 282), 0.0)]
    return {"state": {}, "param_groups": [
        dict(lr=lr, betas=(0.9, 0.999), eps=1e-8, weight_decay=wd, amsgrad=False,
             maximize=False, foreach=None, capturable=False, differentiable=False, fused=None,
             params=list(ids)) for ids, wd in groups]}


def authors_checkpoint(state, ema=None, numpy_lr=False) -> dict:
    """train.py's minloss file (§2.1): epoch, iter, ema, ema_updates, model, optimizer."""
    return {"epoch": 0, "iter": 1199, "ema": ema, "ema_updates": 0, "model": state,
            "optimizer": optimizer_layout(numpy_lr)}


def write_authors_files(folder, matcher=None, carhynet=None):
    """Both files in ``folder``; ``matcher`` / ``carhynet``: objects to save instead."""
    folder.mkdir(parents=True, exist_ok=True)
    torch.save(authors_checkpoint(authors_gmatcher_state()) if matcher is None else matcher,
               folder / MATCHER)
    torch.save(authors_carhynet_state() if carhynet is None else carhynet, folder / CARHYNET)
    return folder


@pytest.fixture(scope="module")
def authors_dir(tmp_path_factory):
    return write_authors_files(tmp_path_factory.mktemp("authors"))


# --- the authors' forward computation, restated ----------------------------------------------
def _bn(sd, prefix, x, channel_dim=0):
    """Eval-mode BatchNorm (eps 1e-5) with the stored statistics; affine only if stored."""
    shape = [1] * x.dim()
    shape[channel_dim] = -1
    out = (x - sd[f"{prefix}.running_mean"].view(shape)) / torch.sqrt(
        sd[f"{prefix}.running_var"].view(shape) + 1e-5)
    if f"{prefix}.weight" in sd:
        out = out * sd[f"{prefix}.weight"].view(shape) + sd[f"{prefix}.bias"].view(shape)
    return out


def authors_gmatcher(sd, data, iterations=20):
    """log-assignment (N+1, M+1) of the authors' GMatcher on one pair, from their state_dict."""
    def conv1d(prefix, x):                              # (C_in, N) -> (C_out, N)
        return sd[f"{prefix}.weight"][:, :, 0] @ x + sd[f"{prefix}.bias"][:, None]

    def positions(xy, width):
        # Their image shape is unpacked from an HWC array as (B, C, H, W): "H" = W, "W" = 3,
        # so x' = (x - 1.5) / (0.7 W), y' = (y - W/2) / (0.7 W) (reference-implementation §3.3).
        x = torch.stack([(xy[:, 0] - 1.5) / (0.7 * width), (xy[:, 1] - width / 2) / (0.7 * width)])
        for j in (0, 3, 6, 9):
            x = torch.relu(_bn(sd, f"kenc.encoder.{j + 1}", conv1d(f"kenc.encoder.{j}", x)))
        return conv1d("kenc.encoder.12", x)

    def graphsage(desc, edges):
        n = desc.shape[0]
        adjacency = torch.zeros(n, n)
        adjacency[edges[:, 0], edges[:, 1]] = adjacency[edges[:, 1], edges[:, 0]] = 1.0
        mean = adjacency / adjacency.sum(1, keepdim=True).clamp(min=1)
        h = torch.cat([desc, desc], dim=1)              # the 128-D descriptor, duplicated
        for i in range(3):
            p = f"gnn_encoder.layers.{i}"
            h = (h @ sd[f"{p}.fc_self.weight"].t() + sd[f"{p}.fc_self.bias"]
                 + (mean @ h) @ sd[f"{p}.fc_neigh.weight"].t())
            h = torch.relu(h) if i < 2 else h
        return h.t()

    def attention(p, x, source):
        q, k, v = (conv1d(f"{p}.proj.{j}", t) for j, t in enumerate((x, source, source)))
        # Their head split: (256, N) viewed as (64, 4, N): channel 4d + h is feature d of head h.
        q, k, v = (t.reshape(64, 4, -1) for t in (q, k, v))
        message = torch.empty_like(q)
        for head in range(4):
            weights = torch.softmax(q[:, head].t() @ k[:, head] / 8.0, dim=1)   # sqrt(64)
            message[:, head] = v[:, head] @ weights.t()
        return conv1d(f"{p}.merge", message.reshape(256, -1))

    def delta(p, x, source):
        h = torch.cat([x, attention(f"{p}.attn", x, source)])
        h = torch.relu(_bn(sd, f"{p}.mlp.1", conv1d(f"{p}.mlp.0", h)))
        return conv1d(f"{p}.mlp.3", h)

    x = [graphsage(data[f"descriptors{k}"], data[f"edges{k}"])
         + positions(data[f"keypoints{k}"], data[f"image_size{k}"][0]) for k in (0, 1)]
    for i in range(18):                                 # even: self, odd: cross
        sources = (x[1], x[0]) if i % 2 else (x[0], x[1])
        deltas = [delta(f"gnn.layers.{i}", x[k], sources[k]) for k in (0, 1)]  # both, then add
        x = [x[0] + deltas[0], x[1] + deltas[1]]
    m0, m1 = conv1d("final_proj", x[0]), conv1d("final_proj", x[1])
    scores = m0.t() @ m1 / 16.0
    n, m = scores.shape
    z = torch.full((n + 1, m + 1), float(sd["bin_score"]))
    z[:n, :m] = scores
    log_total = math.log(n + m)
    log_mu = torch.tensor([-log_total] * n + [math.log(m) - log_total])
    log_nu = torch.tensor([-log_total] * m + [math.log(n) - log_total])
    u, v = torch.zeros(n + 1), torch.zeros(m + 1)
    for _ in range(iterations):
        u = log_mu - torch.logsumexp(z + v[None], dim=1)
        v = log_nu - torch.logsumexp(z + u[:, None], dim=0)
    return z + u[:, None] + v[None] + log_total


def authors_carhynet(sd, x):
    """(N,128) descriptors of the authors' CAR_HyNet on (N,3,32,32) BGR patches in [0,1]."""
    def conv(prefix, x, stride=1, groups=1):
        w = sd[f"{prefix}.weight"]
        return F.conv2d(x, w, sd.get(f"{prefix}.bias"), stride, w.shape[-1] // 2, 1, groups)

    def frn(prefix, x):
        nu2 = x.pow(2).mean(dim=(2, 3), keepdim=True)
        return sd[f"{prefix}.weight"] * x * torch.rsqrt(nu2 + sd[f"{prefix}.eps"].abs()) \
            + sd[f"{prefix}.bias"]

    def tlu(prefix, x):
        return torch.max(x, sd[f"{prefix}.tau"])

    def coord_att(prefix, x):
        h, w = x.shape[2:]
        pooled = torch.cat([x.mean(3, keepdim=True), x.mean(2, keepdim=True).transpose(2, 3)], 2)
        y = _bn(sd, f"{prefix}.bn1", conv(f"{prefix}.conv1", pooled), 1)
        y = y * F.relu6(y + 3) / 6
        gate_rows = torch.sigmoid(conv(f"{prefix}.conv_h", y[:, :, :h]))                # a_h
        gate_cols = torch.sigmoid(conv(f"{prefix}.conv_w", y[:, :, h:].transpose(2, 3)))  # a_w
        return x * gate_cols * gate_rows

    def sandglass(prefix, x):
        c = x.shape[1]
        y = F.relu6(_bn(sd, f"{prefix}.conv.0.1", conv(f"{prefix}.conv.0.0", x, groups=c), 1))
        y = coord_att(f"{prefix}.conv.1", y)
        y = _bn(sd, f"{prefix}.conv.3", conv(f"{prefix}.conv.2", y), 1)
        y = F.relu6(_bn(sd, f"{prefix}.conv.4.1", conv(f"{prefix}.conv.4.0", y), 1))
        y = _bn(sd, f"{prefix}.conv.6", conv(f"{prefix}.conv.5", y, groups=c), 1)
        return x + y                                    # its own identity skip

    x = tlu("layer1.1", frn("layer1.0", x))
    x = tlu("layer1.5", coord_att("layer1.4", frn("layer1.3", conv("layer1.2", x))))
    x1 = tlu("layer2.3", coord_att("layer2.2", frn("layer2.1", conv("layer2.0", x))))
    x = x1 + sandglass("layer2_5", x1)                  # the "double residual"
    x = tlu("layer3.2", frn("layer3.1", conv("layer3.0", x, stride=2)))
    x1 = tlu("layer4.2", frn("layer4.1", conv("layer4.0", x)))
    x = x1 + sandglass("layer4_5", x1)
    x = tlu("layer5.2", frn("layer5.1", conv("layer5.0", x, stride=2)))
    x = tlu("layer6.2", frn("layer6.1", conv("layer6.0", x)))
    x = _bn(sd, "layer7.2", F.conv2d(x, sd["layer7.1.weight"]), 1).flatten(1)
    return x / torch.sqrt(x.pow(2).sum(1, keepdim=True) + 1e-10)


def pair(n=48, m=37, size=(800, 600), seed=3):
    """One pair of random keypoints / unit descriptors / graphs, W != H."""
    gen = torch.Generator().manual_seed(seed)
    data = {}
    for k, count in ((0, n), (1, m)):
        edges = torch.randint(0, count, (3 * count, 2), generator=gen)
        edges = torch.unique(torch.sort(edges, dim=1).values, dim=0)
        data[f"keypoints{k}"] = torch.rand(count, 2, generator=gen) * torch.tensor(size).float()
        data[f"descriptors{k}"] = F.normalize(torch.randn(count, 128, generator=gen), dim=1)
        data[f"edges{k}"] = edges[edges[:, 0] < edges[:, 1]]
        data[f"image_size{k}"] = size
    return data


# --- layouts and numbers -----------------------------------------------------------------------
def test_helper_layouts_are_the_documented_ones():
    sd = authors_gmatcher_state()
    params = sum(v.numel() for k, v in sd.items() if not k.endswith(BUFFERS))
    keys = list(sd)
    assert (len(sd), params) == (348, 12_187_617)
    assert sum(v.numel() for k, v in sd.items() if k.endswith(BUFFERS)) == 19_414
    assert keys[0] == "bin_score" and sd["bin_score"].shape == ()
    assert keys[31] == "gnn.layers.0.attn.merge.weight" and keys[337].startswith("gnn_encoder")
    assert {v.dtype for v in sd.values()} == {torch.float32, torch.int64}
    cd = authors_carhynet_state()
    assert len(cd) == 136
    assert sum(v.numel() for k, v in cd.items() if not k.endswith(BUFFERS + ("eps",))) == 1_346_633
    # this project's CAR-HyNet already has the authors' names and shapes: nothing to convert
    ours = CARHyNet().state_dict()
    assert [(k, v.shape) for k, v in ours.items()] == [(k, v.shape) for k, v in cd.items()]
    # the matcher differs only by the two renames
    theirs = {k.replace("kenc.encoder.", "kenc.").replace("gnn_encoder.", "sage."): tuple(v.shape)
              for k, v in sd.items()}
    assert theirs == {k: tuple(v.shape) for k, v in GNNMatcher().state_dict().items()}


def test_authors_matcher_computes_what_the_authors_forward_computes(authors_dir):
    model = load_gnn_matcher_dir(authors_dir)
    assert model.meta["format"] == "reference" and model.meta["entry"] == "model"
    cfg = model.config
    assert (cfg.keypoint_normalization, cfg.sinkhorn_iterations_eval, cfg.match_threshold) == \
        ("reference", 20, 0.02)
    data = pair()
    with torch.no_grad():
        ours = model(data)
        theirs = authors_gmatcher(authors_gmatcher_state(), data)
    z = ours["log_assignment"]
    # float rounding (measured 5e-6); a dropped head permutation or normalisation is > 0.5
    assert (z - theirs).abs().max() < 1e-4
    assert theirs.abs().max() > 1.0 and (ours["matches0"] >= 0).sum() > 0   # non-trivial
    inner = theirs[:-1, :-1]
    best, partner = inner.max(1)
    mutual = inner.argmax(0)[partner] == torch.arange(len(partner))
    expected = torch.where(mutual & (best.exp() > 0.02), partner, torch.full_like(partner, -1))
    assert torch.equal(ours["matches0"], expected)


def test_authors_carhynet_computes_what_the_authors_forward_computes(authors_dir):
    net = load_carhynet(authors_dir)
    assert net.meta["format"] == "reference" and "authors' CAR-HyNet" in net.meta["weights"]
    patches = torch.rand(6, 3, 32, 32, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        ours, theirs = net(patches), authors_carhynet(authors_carhynet_state(), patches)
    assert (ours - theirs).abs().max() < 1e-5


def test_patches_reach_carhynet_in_bgr_order(photo_bgr):
    """The authors' in-channel 0 of layer1.2 is blue: a blue-only image fills channel 0 only."""
    from features.patches import extract_patches
    from features.sift import detect_sift
    blue = photo_bgr.copy()
    blue[:, :, 1:] = 0
    patches = extract_patches(blue, detect_sift(blue, 40))
    assert patches.shape[1] == 3 and patches[:, 0].max() > 0.5
    assert patches[:, 1:].max() == 0.0 and 0.0 <= patches.min() and patches.max() <= 1.0


# --- containers, prefixes, DGL names -----------------------------------------------------------
def test_ema_model_and_bare_state_dict_entries():
    model_sd, ema_sd = authors_gmatcher_state(0), authors_gmatcher_state(7)
    from_ema = load_reference_matcher(authors_checkpoint(model_sd, ema=ema_sd), "x.pt")
    assert from_ema.meta["entry"] == "ema"
    assert torch.equal(from_ema.state_dict()["kenc.0.weight"], ema_sd["kenc.encoder.0.weight"])
    bare = load_reference_matcher(model_sd, "x.pt")
    assert bare.meta["entry"] == "state_dict"
    assert torch.equal(bare.state_dict()["sage.layers.2.fc_self.bias"],
                       model_sd["gnn_encoder.layers.2.fc_self.bias"])


def test_a_carhynet_run_checkpoint_gives_its_weight_average_to_init():
    """train.py --model carhynet --init RUN/best.pt of an --ema run starts from the average
    validation scored, as the matcher's --init does (it took the raw weights)."""
    from models.reference_checkpoints import init_state
    torch.manual_seed(0)
    raw, average = CARHyNet().state_dict(), CARHyNet().state_dict()
    state, _, _, said = init_state({"model": raw, "ema": average, "model_name": "carhynet"},
                                   "best.pt", "carhynet")
    assert all(torch.equal(state[k], average[k]) for k in average) and "'ema'" in said
    state, _, _, said = init_state({"model": raw, "ema": None}, "best.pt", "carhynet")
    assert all(torch.equal(state[k], raw[k]) for k in raw) and "'ema'" not in said


def test_older_dgl_sageconv_names_convert_to_the_same_model():
    sd = authors_gmatcher_state()
    want = load_reference_matcher(sd, "x.pt").state_dict()
    dgl_06, dgl_05 = OrderedDict(), OrderedDict()
    for key, value in sd.items():
        if key.startswith("gnn_encoder.") and key.endswith("fc_self.bias"):
            layer = key[:-len(".fc_self.bias")]
            dgl_06[f"{layer}.bias"] = value             # 0.6-0.9: one bias on the layer
            dgl_05[key] = value - 0.25                  # <= 0.5: a bias on both Linears
            dgl_05[f"{layer}.fc_neigh.bias"] = torch.full_like(value, 0.25)
        else:
            dgl_06[key] = dgl_05[key] = value
    for state, note in ((dgl_06, "0.6-0.9"), (dgl_05, "<= 0.5")):
        got = load_reference_matcher(state, "x.pt")
        assert any(note in n for n in got.meta["conversions"])
        for key, value in want.items():
            torch.testing.assert_close(got.state_dict()[key], value, rtol=0, atol=1e-6)


def test_module_prefix_on_every_key_loads_and_a_partial_prefix_does_not(tmp_path):
    sd = authors_gmatcher_state()
    torch.save(authors_checkpoint({f"module.{k}": v for k, v in sd.items()}), tmp_path / MATCHER)
    model = load_gnn_matcher(tmp_path / MATCHER)
    assert "'module.' prefix stripped" in model.meta["weights"]
    assert torch.equal(model.state_dict()["bin_score"], sd["bin_score"])
    gmodel = load_reference_matcher({f"gmodel.{k}": v for k, v in sd.items()}, "x.pt")
    assert torch.equal(gmodel.state_dict()["final_proj.bias"], sd["final_proj.bias"])
    partial = dict(sd)
    partial["module.bin_score"] = partial.pop("bin_score")
    with pytest.raises(CheckpointFormatError, match="unexpected key module.bin_score"):
        load_reference_matcher(partial, "x.pt")


# --- strict loading ----------------------------------------------------------------------------
def _broken(case: str) -> OrderedDict:
    sd = authors_gmatcher_state()
    if case == "missing":
        del sd["gnn.layers.5.mlp.1.running_var"]
    elif case == "extra":
        sd["input_proj.weight"] = torch.zeros(256, 256, 1)
    else:                                               # a (1,)-shaped dustbin score
        sd["bin_score"] = sd["bin_score"].reshape(1)
    return sd


BROKEN = {"missing": "missing key gnn.layers.5.mlp.1.running_var",
          "extra": "unexpected key input_proj.weight",
          "shape": "key bin_score has shape (1,), expected ()"}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_missing_extra_or_misshaped_key_is_a_one_line_error(tmp_path, authors_dir, capsys,
                                                           warped_pair, case):
    with pytest.raises(CheckpointFormatError) as info:
        load_reference_matcher(authors_checkpoint(_broken(case)), "x.pt")
    assert BROKEN[case] in str(info.value) and "\n" not in str(info.value)
    folder = tmp_path / "w"
    folder.mkdir()
    torch.save(authors_checkpoint(_broken(case)), folder / MATCHER)
    os.symlink(authors_dir / CARHYNET, folder / CARHYNET)
    p0 = tmp_path / "a.png"
    cv2.imwrite(str(p0), warped_pair[0][:128, :128])
    assert match.main(["--image0", str(p0), "--image1", str(p0), "--method", "gims",
                       "--weights", str(folder)]) == 2
    err = capsys.readouterr().err
    assert BROKEN[case] in err and err.count("\n") == 1 and "Traceback" not in err
    if case == "missing":  # evaluate.py reads every weight file before any pair
        assert evaluate.main(["--set", "samples", "--methods", "gims", "--weights", str(folder),
                              "--limit", "1", "--output", str(tmp_path / "e"),
                              "--no_progress"]) == 2
        err = capsys.readouterr().err
        assert BROKEN[case] in err and err.count("\n") == 1 and "Traceback" not in err


def test_carhynet_is_loaded_strictly_too(tmp_path):
    sd = authors_carhynet_state()
    sd["layer3.1.weight"] = sd["layer3.1.weight"].reshape(64)     # FRN gamma must stay 4-D
    torch.save(sd, tmp_path / CARHYNET)
    with pytest.raises(CheckpointFormatError, match=r"key layer3.1.weight has shape \(64,\), "
                                                    r"expected \(1, 64, 1, 1\)"):
        load_carhynet(tmp_path)


def _project_matcher_file(path, **changes):
    """A small matcher file in this project's format, with some entries replaced."""
    model = GNNMatcher({"attention_layers": ["self", "cross"], "match_threshold": 0.02})
    save_gnn_matcher(model, path)
    ckpt = torch.load(path, weights_only=True)
    ckpt.update(changes)
    torch.save(ckpt, path)


@pytest.mark.parametrize("changes, words", [
    (dict(meta=None), "'meta' is a NoneType"),
    (dict(meta="notes"), "'meta' is a str"),
    (dict(config=None), "'config' is a NoneType"),   # it loaded with the default threshold
    (dict(ema=torch.zeros(3)), "'ema' is a Tensor"),
    (dict(config={"num_heads": 3}), "not divisible by num_heads 3"),
    (dict(config={"newkey": 1}), "unknown GNNMatcher config keys: ['newkey']"),
])
def test_a_malformed_matcher_file_is_one_line_naming_it(tmp_path, capsys, changes, words):
    path = tmp_path / MATCHER
    _project_matcher_file(path, **changes)
    with pytest.raises(ValueError) as info:
        load_gnn_matcher(path)
    assert str(info.value).startswith(f"{path}: ") and words in str(info.value)
    if changes.get("config", {}) is None or "ema" in changes:   # train.py --init's reader
        from models.reference_checkpoints import init_state
        with pytest.raises(CheckpointFormatError, match=f"^{path}: .*{words}"):
            init_state(torch.load(path, weights_only=True), path, "gims")


def test_weights_with_nan_or_inf_are_refused_naming_file_and_key(tmp_path):
    path = tmp_path / MATCHER
    model = GNNMatcher({"attention_layers": ["self", "cross"]})
    with torch.no_grad():
        model.final_proj.weight[0, 0] = float("inf")
    save_gnn_matcher(model, path, half=True)
    with pytest.raises(ValueError, match=rf"^{path}: key final_proj.weight holds NaN or inf"):
        load_gnn_matcher(path)
    torch.manual_seed(0)
    net = CARHyNet()
    with torch.no_grad():
        next(net.parameters())[0] = float("nan")
    save_carhynet(net, tmp_path / "car_hynet.pt")
    with pytest.raises(CheckpointFormatError, match=rf"^{tmp_path / 'car_hynet.pt'}: key "
                                                     rf"\S+ holds NaN or infinite values"):
        load_carhynet(tmp_path)


def test_truncated_file_is_a_clear_error(tmp_path, authors_dir, capsys):
    data = (authors_dir / MATCHER).read_bytes()
    (tmp_path / MATCHER).write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="cannot read weight file") as info:
        load_gnn_matcher(tmp_path / MATCHER)
    assert "\n" not in str(info.value)
    (tmp_path / CARHYNET).write_bytes((authors_dir / CARHYNET).read_bytes()[:1000])
    assert match.main(["--method", "scn", "--weights", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "cannot read weight file" in err and CARHYNET in err and err.count("\n") == 1


@pytest.mark.parametrize("data, words", [
    (bytes(range(30, 230)), "not a PyTorch weight file (Unsupported operand"),
    (b"", "truncated, corrupt or not a PyTorch weight file (EOFError)"),
])
def test_garbage_and_empty_files_say_what_they_are(tmp_path, data, words):
    """Not torch's advice on weights_only=False, cut at 200 characters: the cause, whole."""
    (tmp_path / "bad.pt").write_bytes(data)
    with pytest.raises(ValueError) as info:
        load_checkpoint(tmp_path / "bad.pt")
    message = str(info.value)
    assert words in message and "weights_only" not in message and message.endswith(")")


def test_untrusted_checkpoint_needs_the_explicit_flag(tmp_path, authors_dir, capsys):
    folder = tmp_path / "w"
    folder.mkdir()
    torch.save(authors_checkpoint(authors_gmatcher_state(), numpy_lr=True), folder / MATCHER)
    os.symlink(authors_dir / CARHYNET, folder / CARHYNET)
    with pytest.raises(UntrustedCheckpointError, match="--trust_checkpoint") as info:
        load_gnn_matcher_dir(folder)
    assert "numpy" in str(info.value) and "\n" not in str(info.value)
    assert match.main(["--method", "gims", "--weights", str(folder)]) == 2
    err = capsys.readouterr().err
    assert "--trust_checkpoint" in err and err.count("\n") == 1 and "Traceback" not in err
    model = load_gnn_matcher_dir(folder, trust_checkpoint=True)
    assert model.meta["format"] == "reference"
    from matching.pipeline import MatchOptions, Matcher
    matcher = Matcher(MatchOptions(method="gims"), weights_dir=folder, trust_checkpoint=True)
    assert matcher.match_threshold == 0.02


def test_both_formats_in_one_folder_use_the_projects_files_and_say_so(tmp_path, authors_dir):
    folder = tmp_path / "both"
    folder.mkdir()
    for name in (MATCHER, CARHYNET):
        os.symlink(authors_dir / name, folder / name)
    save_carhynet(CARHyNet(), folder / "car_hynet.pt")
    found = resolve_weight_file("carhynet", folder)
    assert found.path.name == "car_hynet.pt" and found.ignored.name == CARHYNET
    assert resolve_weight_file("gnn", folder).path.name == MATCHER
    lines = weights_lines(load_carhynet(folder), load_gnn_matcher_dir(folder))
    assert any(line.startswith("notice: ") and CARHYNET in line and "ignored" in line
               for line in lines)
    assert any("different sources" in line for line in lines)      # project CAR-HyNet + theirs
    settings = weights_lines(None, load_gnn_matcher_dir(folder), 0.1, 20, 2, 7)[-1]
    assert "match threshold 0.1 (yours; the authors' 0.02)" in settings
    assert "AGC β/α/θ 20/2/7 (yours; the authors' 15/2/7)" in settings
    save_gnn_matcher(GNNMatcher(dict(attention_layers=["self", "cross"])),
                     folder / "gims_matcher.pt")
    assert resolve_weight_file("gnn", folder).ignored.name == MATCHER
    assert load_gnn_matcher_dir(folder).meta.get("format") != "reference"


def test_init_reads_every_accepted_source_through_the_same_loader(tmp_path, authors_dir):
    from argparse import Namespace
    from models.reference_checkpoints import load_init_weights
    args = Namespace(trust_checkpoint=False, keypoint_normalization=None)
    net = CARHyNet()
    line = load_init_weights(net, authors_dir / CARHYNET, "carhynet", args)
    assert line == f"init: authors' CAR-HyNet state_dict {authors_dir / CARHYNET}"
    assert torch.equal(net.state_dict()["layer7.1.weight"],
                       authors_carhynet_state()["layer7.1.weight"])
    # a run's training checkpoint holds RNG state: only with --trust_checkpoint
    small = GNNMatcher(dict(attention_layers=["self", "cross"]))
    run_ckpt = tmp_path / "best.pt"
    torch.save({"model_name": "gims", "model": small.state_dict(), "rng": np.random.get_state(),
                "args": {"keypoint_normalization": "reference"}}, run_ckpt)
    target = GNNMatcher(dict(attention_layers=["self", "cross"]))
    with pytest.raises(UntrustedCheckpointError, match="--trust_checkpoint"):
        load_init_weights(target, run_ckpt, "gims", args)
    args.trust_checkpoint = True
    assert load_init_weights(target, run_ckpt, "gims", args).startswith("init: training checkpoint")
    assert args.keypoint_normalization == target.config.keypoint_normalization == "reference"
    assert torch.equal(target.state_dict()["bin_score"], small.state_dict()["bin_score"])


# --- the command lines -------------------------------------------------------------------------
def test_match_py_runs_the_authors_files(tmp_path, authors_dir, warped_pair, capsys):
    img0, img1, _ = warped_pair
    p0, p1, out = tmp_path / "a.png", tmp_path / "b.png", tmp_path / "m.npz"
    cv2.imwrite(str(p0), img0)
    cv2.imwrite(str(p1), img1)
    assert match.main(["--image0", str(p0), "--image1", str(p1), "--method", "gims",
                       "--weights", str(authors_dir), "--max_keypoints", "256",
                       "--output", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert f"weights: authors' GMatcher checkpoint {authors_dir / MATCHER} (model)" in stdout
    assert f"weights: authors' CAR-HyNet state_dict {authors_dir / CARHYNET}" in stdout
    assert ("authors' matcher settings: keypoint normalisation 'reference', Sinkhorn 20 "
            "iterations, match threshold 0.02, AGC β/α/θ 15/2/7") in stdout
    with np.load(out) as z:
        assert len(z["keypoints0"]) == 256 and "kept0" in z.files


def test_evaluate_py_runs_the_authors_files(tmp_path, authors_dir, capsys):
    out = tmp_path / "eval"
    assert evaluate.main(["--set", "samples", "--weights", str(authors_dir), "--limit", "1",
                          "--max_keypoints", "256", "--no_progress", "--output", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "weights: authors' GMatcher checkpoint" in stdout
    assert "match threshold 0.02, AGC β/α/θ 15/2/7" in stdout
    rows = json.loads((out / "auc.json").read_text())["methods"]
    assert set(rows) == {"ssn", "scn", "dgims", "gims"}


@pytest.fixture(scope="module")
def photo_folder(tmp_path_factory):
    """Four textured 200x150 photographs (crops of scikit-image samples)."""
    from skimage import data
    folder = tmp_path_factory.mktemp("photos")
    for k, img in enumerate([data.astronaut(), data.coffee(), data.chelsea(), data.rocket()]):
        bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(folder / f"img{k}.jpg"), cv2.resize(bgr[:300, :400], (200, 150)))
    return folder


def test_train_init_fine_tunes_from_the_authors_checkpoint(tmp_path, authors_dir, photo_folder,
                                                           capsys):
    from training import checkpoint
    carhynet_dir = tmp_path / "carhynet"
    carhynet_dir.mkdir()
    torch.manual_seed(0)
    save_carhynet(CARHyNet(), carhynet_dir / "car_hynet.pt")   # training's validation wants .pt
    out, export = tmp_path / "run", tmp_path / "export"
    assert train.main(["--model", "gims", "--data", str(photo_folder), "--output", str(out),
                       "--max_steps", "1", "--val_every", "5", "--carhynet_weights",
                       str(carhynet_dir), "--pair_workers", "0", "--init",
                       str(authors_dir / MATCHER), "--lr", "0", "--export", str(export),
                       "--cache", str(tmp_path / "cache"), "--size", "160", "120",
                       "--max_keypoints", "96", "--heldout", "1", "--val", "1",
                       "--val_pairs", "1", "--cache_workers", "1", "--save_every", "1"]) == 0
    assert f"init: authors' GMatcher checkpoint {authors_dir / MATCHER} (model); keypoint " \
           "normalisation 'reference'" in capsys.readouterr().out
    ckpt = checkpoint.load(out / "last.pt", "gims")
    assert ckpt["args"]["keypoint_normalization"] == "reference"
    theirs = authors_gmatcher_state()
    for key, value in ckpt["model"].items():           # lr 0: the weights did not move
        if key.endswith("weight") and value.is_floating_point():
            name = key.replace("kenc.", "kenc.encoder.", 1) if key.startswith("kenc.") else key
            name = name.replace("sage.", "gnn_encoder.", 1)
            torch.testing.assert_close(value, theirs[name])
    exported = load_gnn_matcher(export / "gims_matcher.pt")
    assert exported.config.keypoint_normalization == "reference"


def test_the_optimiser_defaults_follow_the_init_files_lineage(tmp_path, authors_dir):
    """The shipped matcher is the descriptor start itself: --init from it (or from a run of that
    lineage) takes the start's 1e-5, the authors' checkpoint the reference's 1e-4."""
    import train
    from models.gnn_matcher import GNNMatcher, save_gnn_matcher
    from models.matcher_init import descriptor_preserving_init_
    ours = tmp_path / "gims_matcher.pt"
    save_gnn_matcher(descriptor_preserving_init_(GNNMatcher()), ours, {})
    base = ["--model", "gims", "--data", "x"]
    start = train.parse_args([*base, "--init", str(ours)])
    assert (start.lr, start.weight_decay, start.warmup) == (1e-5, 0.0, 100)
    authors = train.parse_args([*base, "--init", str(authors_dir / MATCHER),
                                "--trust_checkpoint"])
    assert (authors.lr, authors.weight_decay, authors.warmup) == (1e-4, 5e-4, 1000)
    assert train.parse_args([*base, "--init", str(ours), "--lr", "3e-5"]).lr == 3e-5
    random_run = tmp_path / "last.pt"
    torch.save({"model": GNNMatcher().state_dict(), "args": {"matcher_init": "random"}},
               random_run)
    assert train.parse_args([*base, "--init", str(random_run)]).lr == 1e-4

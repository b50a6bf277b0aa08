"""The descriptor-preserving initialisation: an untrained matcher is log-Sinkhorn over scaled
cosine similarities of its input descriptors, with either SAGE backend, and it can still learn."""

import math

import pytest
import torch

from models.gnn_matcher import GNNMatcher
from models.losses import assignment_nll
from models.matcher_init import descriptor_preserving_init_, init_score_factor
from models.sinkhorn import log_optimal_transport, sinkhorn_log
from test_gnn_matcher import image, pair_data, synthetic_pair
from test_sage import count_dgl_layer_calls


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def direct_log_sinkhorn(scores: torch.Tensor, bin_score: float, iterations: int) -> torch.Tensor:
    """The expected value written out apart from models.sinkhorn, in float64: scores (N, M)
    plus a dustbin row and column of bin_score; row marginals 1 per keypoint and M for the
    dustbin, columns 1 and N, over N + M; u then v per iteration from zero; returns
    log P + log(N + M), (N+1, M+1)."""
    n, m = scores.shape
    z = torch.full((n + 1, m + 1), float(bin_score), dtype=torch.float64)
    z[:n, :m] = scores.double()
    total = float(n + m)
    log_rows = torch.log(torch.tensor([1.0] * n + [float(m)], dtype=torch.float64) / total)
    log_cols = torch.log(torch.tensor([1.0] * m + [float(n)], dtype=torch.float64) / total)
    u = torch.zeros(n + 1, dtype=torch.float64)
    v = torch.zeros(m + 1, dtype=torch.float64)
    for _ in range(iterations):
        u = log_rows - torch.logsumexp(z + v[None, :], dim=1)
        v = log_cols - torch.logsumexp(z + u[:, None], dim=0)
    return z + u[:, None] + v[None, :] + math.log(total)


@pytest.mark.parametrize("backend", ["torch", "dgl"])
@pytest.mark.parametrize("train", [True, False])
@pytest.mark.parametrize("scale,bin_score", [(10.0, 1.0), (7.0, 4.0)])
def test_untrained_matcher_is_log_sinkhorn_over_scaled_cosine(backend, train, scale, bin_score,
                                                              monkeypatch):
    torch.manual_seed(0)
    model = descriptor_preserving_init_(GNNMatcher({"sage_backend": backend}), scale, bin_score)
    dgl_calls = count_dgl_layer_calls(monkeypatch)
    if backend == "dgl":
        assert model.sage.resolve_backend(torch.device("cpu")) == "dgl"
    model.train(train)
    gen = torch.Generator().manual_seed(3)
    data = pair_data(image(120, gen), image(90, gen))
    with torch.no_grad():
        out = model(data)
    assert len(dgl_calls) == (6 if backend == "dgl" else 0)   # 3 layers x 2 images
    cos = data["descriptors0"] @ data["descriptors1"].t()
    factor = init_score_factor(model.config, scale)
    assert factor == pytest.approx(scale * scale / 8)
    expected = direct_log_sinkhorn(factor * cos, bin_score, model.sinkhorn_steps())
    torch.testing.assert_close(out["log_assignment"].double(), expected, rtol=0, atol=1e-4)


def test_size_dustbin_raises_the_dustbin_score_of_large_keypoints():
    """Config size_dustbin (A, S0): keypoint i's dustbin entry is bin_score + A * max(0,
    log2(size_i / S0)); the corner keeps bin_score. A per-call value overrides the config's,
    and the matcher refuses to guess sizes it was not given."""
    torch.manual_seed(0)
    model = descriptor_preserving_init_(GNNMatcher({"sage_backend": "torch",
                                                    "size_dustbin": [20.0, 8.0]}), 10.0)
    model.eval()
    data, _, _ = synthetic_pair(70, 50, seed=1)    # image sizes 70 and 70
    gen = torch.Generator().manual_seed(3)
    sizes = {k: torch.rand(70, generator=gen) * 30 + 1 for k in "01"}
    data.update(sizes0=sizes["0"], sizes1=sizes["1"])
    with torch.no_grad():
        out = model(data)
        plain = model(data, size_dustbin=(0.0, 8.0))
    cos = data["descriptors0"] @ data["descriptors1"].t()
    couplings = torch.full((71, 71), 1.0)
    couplings[:70, :70] = 12.5 * cos
    couplings[:70, 70] += 20 * torch.log2(sizes["0"] / 8).clamp(min=0)
    couplings[70, :70] += 20 * torch.log2(sizes["1"] / 8).clamp(min=0)
    expected = sinkhorn_log(couplings, model.sinkhorn_steps())
    torch.testing.assert_close(out["log_assignment"], expected, rtol=0, atol=1e-4)
    flat = log_optimal_transport(12.5 * cos, torch.tensor(1.0), model.sinkhorn_steps())
    torch.testing.assert_close(plain["log_assignment"], flat, rtol=0, atol=1e-4)
    large = sizes["0"] > 16                       # a doubling and more: dustbin score >= 21
    assert (plain["matches0"][large] >= 0).sum() > 5 and (out["matches0"][large] >= 0).sum() == 0
    del data["sizes1"]
    with pytest.raises(ValueError, match="pass sizes1"):
        model(data)
    with pytest.raises(ValueError, match="slope >= 0"):
        GNNMatcher({"size_dustbin": [-1.0, 8.0]})


def test_scale_input_starts_as_the_same_descriptor_matcher_and_learns_from_the_sizes():
    """keypoint_inputs 'xy_scale' (DEVIATIONS M19): 32 more parameters, all in the position
    encoder's first conv. Untrained it is the same log-Sinkhorn over scaled cosine, whatever
    the sizes; an (x, y) start loaded into it (train.py --init) keeps its values and output;
    one step later the output depends on the sizes; without sizes it says what it needs."""
    from models.gnn_matcher import widen_keypoint_encoder
    torch.manual_seed(0)
    plain = descriptor_preserving_init_(GNNMatcher({"sage_backend": "torch"}))
    model = descriptor_preserving_init_(GNNMatcher({"sage_backend": "torch",
                                                    "keypoint_inputs": "xy_scale"}))
    assert model.num_parameters() - plain.num_parameters() == 32
    assert model.kenc[0].weight.shape[1] == 3
    model.load_state_dict(widen_keypoint_encoder(plain.state_dict(), model.state_dict()))
    torch.testing.assert_close(model.kenc[0].weight[:, :2], plain.kenc[0].weight)
    data, gt0, gt1 = synthetic_pair(70, 50, seed=1)
    gen = torch.Generator().manual_seed(3)
    data.update(sizes0=torch.rand(70, generator=gen) * 30 + 1,
                sizes1=torch.rand(70, generator=gen) * 30 + 1)
    other = dict(data, sizes0=data["sizes0"].flip(0) * 2)
    model.eval()
    plain.eval()
    with torch.no_grad():
        out, moved = model(data)["log_assignment"], model(other)["log_assignment"]
        torch.testing.assert_close(out, plain(data)["log_assignment"], rtol=0, atol=1e-5)
    torch.testing.assert_close(out, moved, rtol=0, atol=1e-5)
    model.train()
    opt = torch.optim.SGD(model.parameters(), lr=1e-2)
    loss = assignment_nll(model(data)["log_assignment"], gt0, gt1)["total"]
    opt.zero_grad()
    loss.backward()
    opt.step()
    model.eval()
    with torch.no_grad():
        after, after_moved = model(data)["log_assignment"], model(other)["log_assignment"]
    assert (after - after_moved).abs().max() > 1e-4
    del data["sizes1"]
    with pytest.raises(ValueError, match="keypoint_inputs 'xy_scale'.*pass sizes1"):
        model(data)
    with pytest.raises(ValueError, match="keypoint_inputs must be one of"):
        GNNMatcher({"keypoint_inputs": "xyz"})


def test_init_changes_values_only():
    reference = GNNMatcher()
    model = descriptor_preserving_init_(GNNMatcher())
    assert model.num_parameters() == reference.num_parameters() == 12_187_617
    a, b = reference.state_dict(), model.state_dict()
    assert list(a) == list(b)
    assert all(a[k].shape == b[k].shape for k in a)


def test_random_network_is_not_the_descriptor_matcher():
    """Guards the test above against passing for any network."""
    torch.manual_seed(0)
    model = GNNMatcher({"sage_backend": "torch"}).eval()
    gen = torch.Generator().manual_seed(3)
    data = pair_data(image(60, gen), image(50, gen))
    with torch.no_grad():
        out = model(data)
    cos = data["descriptors0"] @ data["descriptors1"].t()
    expected = log_optimal_transport(12.5 * cos, torch.tensor(1.0), model.sinkhorn_steps())
    assert (out["log_assignment"] - expected).abs().max() > 1.0


def test_every_parameter_learns_from_the_init():
    """The zeroed gates open after one step; after two, every parameter has had a gradient."""
    torch.manual_seed(0)
    model = descriptor_preserving_init_(GNNMatcher({"sage_backend": "torch"}))
    model.config.sinkhorn_iterations = 10
    model.train()
    data, gt0, gt1 = synthetic_pair(40, 25, seed=1)
    opt = torch.optim.Adam(model.parameters(), lr=1e-5)   # small: Adam moves every weight by ~lr at first
    touched = {name: False for name, _ in model.named_parameters()}
    for _ in range(2):
        loss = assignment_nll(model(data)["log_assignment"], gt0, gt1)["total"]
        opt.zero_grad()
        loss.backward()
        for name, p in model.named_parameters():
            touched[name] |= p.grad is not None and bool(p.grad.abs().sum() > 0)
        opt.step()
    assert all(touched.values()), [k for k, v in touched.items() if not v]


def test_init_matches_true_partners_of_a_noisy_copy():
    """With real-looking input (a noisy copy), the init alone finds most true pairs."""
    model = descriptor_preserving_init_(GNNMatcher({"sage_backend": "torch"})).eval()
    data, gt0, _ = synthetic_pair(80, 60, seed=2)
    with torch.no_grad():
        out = model(data, match_threshold=0.0)
    m = out["matches0"]
    correct = ((m == gt0) & (gt0 >= 0)).sum()
    assert correct >= 55


def test_zero_attention_layers_are_skipped_without_changing_the_output(monkeypatch):
    """The start's 18 attention layers update nothing: skipping them (the fast path) gives
    the very log-assignment that computing them gives; a layer with a non-zero update, or one
    whose zero conv still trains, is computed."""
    from models.attention import AttentionalPropagation
    torch.manual_seed(0)
    model = descriptor_preserving_init_(GNNMatcher({"sage_backend": "torch"})).eval()
    gen = torch.Generator().manual_seed(3)
    data = pair_data(image(70, gen), image(60, gen))
    calls = []
    original = AttentionalPropagation.forward

    def counted(self, x, source):
        calls.append(1)
        return original(self, x, source)

    monkeypatch.setattr(AttentionalPropagation, "forward", counted)
    with torch.no_grad():
        fast = model(data)["log_assignment"]
        assert calls == []                                   # every layer skipped
        monkeypatch.setattr(AttentionalPropagation, "is_identity", lambda self: False)
        full = model(data)["log_assignment"]
        assert len(calls) == 2 * len(model.gnn.layers)       # both images, every layer
    torch.testing.assert_close(fast, full, rtol=0, atol=0)
    monkeypatch.undo()

    layer = model.gnn.layers[5]
    with torch.no_grad():
        assert layer.is_identity()
    assert not layer.is_identity()                           # trains: the gradient needs it
    layer.requires_grad_(False)
    assert layer.is_identity()
    with torch.no_grad():
        layer.mlp[-1].bias[3] = 0.1
        assert not layer.is_identity()


def test_encoder_size_response_benchmark(tmp_path, capsys):
    """benchmarks/encoder_size_response.py: 0 for the untrained start (its encoder ends in
    zeros), > 0 once the encoder's last layer moves; an (x, y) file is a one-line error."""
    from models.gnn_matcher import save_gnn_matcher
    from test_evaluation_metrics import _benchmark
    bench = _benchmark("encoder_size_response")
    torch.manual_seed(0)
    model = descriptor_preserving_init_(GNNMatcher({"keypoint_inputs": "xy_scale"})).eval()
    base, response = bench.size_response(model, [3.0, 64.0])
    assert base == 0.0 and response == {3.0: 0.0, 64.0: 0.0}
    with torch.no_grad():
        model.kenc[-1].weight.normal_(std=0.1)
    _, response = bench.size_response(model, [8.0, 64.0])
    assert response[8.0] == 0.0 and response[64.0] > 0.01
    save_gnn_matcher(model, tmp_path / "scale.pt")
    assert bench.main([str(tmp_path / "scale.pt")]) == 0
    assert "size 64 px" in capsys.readouterr().out
    save_gnn_matcher(GNNMatcher(), tmp_path / "xy.pt")
    assert bench.main([str(tmp_path / "xy.pt")]) == 2
    assert "reads no size" in capsys.readouterr().err


def test_weight_interpolation_benchmark(tmp_path, capsys):
    """benchmarks/weight_interpolation.py: alpha 0 / 1 give the two ends exactly, 0.5 their
    mean; integer tensors come from the start; another architecture is a one-line error."""
    from models.gnn_matcher import save_gnn_matcher
    from test_evaluation_metrics import _benchmark
    bench = _benchmark("weight_interpolation")
    torch.manual_seed(0)
    start = descriptor_preserving_init_(GNNMatcher())
    save_gnn_matcher(start, tmp_path / "start.pt")
    end = {k: v + 1.0 if v.is_floating_point() else v + 3 for k, v in start.state_dict().items()}
    torch.save({"model_name": "gims", "model": end}, tmp_path / "end.pt")
    a, b = bench.load_state(tmp_path / "start.pt"), bench.load_state(tmp_path / "end.pt")
    for alpha in (0.0, 0.5, 1.0):
        mixed = bench.interpolate(a, b, alpha)
        for k, v in a.items():
            if v.is_floating_point():
                torch.testing.assert_close(mixed[k], v + alpha)
            else:
                assert torch.equal(mixed[k], v)
    # A checkpoint of an --ema run: its average by default, its raw weights on request.
    average = {k: v + 2.0 if v.is_floating_point() else v for k, v in end.items()}
    torch.save({"model_name": "gims", "model": end, "ema": average}, tmp_path / "ema.pt")
    name = "kenc.0.weight"
    for which, shift in (("auto", 2.0), ("ema", 2.0), ("model", 0.0)):
        torch.testing.assert_close(bench.load_state(tmp_path / "ema.pt", which)[name],
                                   end[name] + shift)
    with pytest.raises(ValueError, match="no weight average"):
        bench.load_state(tmp_path / "end.pt", "ema")
    save_gnn_matcher(GNNMatcher({"keypoint_inputs": "xy_scale"}), tmp_path / "other.pt")
    assert bench.main(["--start", str(tmp_path / "start.pt"), "--end", str(tmp_path / "other.pt"),
                       "--output", str(tmp_path / "out.jsonl")]) == 2
    assert "different tensors" in capsys.readouterr().err


def test_start_variants_reset_only_the_scale_and_the_dustbin():
    """benchmarks/start_variants.py turns a saved start into the start of another (s, bin):
    the same as initialising with those values, every other tensor untouched; a matcher whose
    final_proj is no longer s*I (trained) is refused."""
    from benchmark_scripts import load_benchmark
    variants = load_benchmark("start_variants")
    torch.manual_seed(0)
    model = descriptor_preserving_init_(GNNMatcher(), 10.0, 1.0)
    saved = {"config": model.config.to_dict(), "meta": {"step": 0},
             "model": {k: v.clone() for k, v in model.state_dict().items()}}
    out = variants.variant(saved, 12.0, 2.0)
    expected = descriptor_preserving_init_(model, 12.0, 2.0).state_dict()
    assert out["model"].keys() == expected.keys()
    for key, value in expected.items():
        torch.testing.assert_close(out["model"][key], value, rtol=0, atol=0, msg=key)
    assert out["meta"]["start_variant"] == {"scale": 12.0, "bin_score": 2.0, "from_scale": 10.0}
    assert variants.start_scale(out["model"]) == 12.0
    trained = dict(saved["model"])
    trained["final_proj.weight"] = trained["final_proj.weight"] + 1e-3
    with pytest.raises(ValueError, match="not the untrained start"):
        variants.start_scale(trained)

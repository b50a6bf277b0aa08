"""The GNN matcher exported to ONNX (models/onnx_export.py, export_onnx.py, match.py --onnx)."""
import cv2
import numpy as np
import onnxruntime
import pytest
import torch

import export_onnx
import match
from models.gnn_matcher import GNNMatcher, load_gnn_matcher, save_gnn_matcher
from models.onnx_export import (META_CARHYNET, META_THRESHOLD, OnnxGNNMatcher, as_model_data,
                                example_inputs, export_matcher)


@pytest.fixture(scope="module")
def trained_like(tmp_path_factory):
    """A random matcher with every part active (edges matter, attention is not the identity),
    two attention layers to keep the export short, and its ONNX file."""
    torch.manual_seed(0)
    model = GNNMatcher({"attention_layers": ("self", "cross")}).eval()
    path = tmp_path_factory.mktemp("onnx") / "random.onnx"
    export_matcher(model, path)
    return model, path


def _compare(model, runner, inputs, threshold):
    data = as_model_data(inputs)
    with torch.no_grad():
        want = model(data, match_threshold=threshold)
    got = runner(data, match_threshold=threshold)
    torch.testing.assert_close(got["log_assignment"], want["log_assignment"],
                               atol=1e-4, rtol=1e-4)
    assert torch.equal(got["matches0"], want["matches0"])
    torch.testing.assert_close(got["matching_scores0"], want["matching_scores0"],
                               atol=1e-5, rtol=1e-4)
    return got


def test_the_file_reproduces_the_model_on_pairs_of_other_sizes(trained_like):
    model, path = trained_like
    runner = OnnxGNNMatcher(path)
    for sizes, seed in (((120, 90), 3), ((7, 300), 4), ((2, 2), 5)):
        _compare(model, runner, example_inputs(*sizes, seed=seed), threshold=0.0)
    # the graph matters in this model: other edges, other output, still reproduced
    inputs = list(example_inputs(60, 50, seed=6))
    inputs[2] = torch.stack([torch.zeros(59, dtype=torch.long), torch.arange(1, 60)], dim=1)
    inputs[6] = torch.zeros((0, 2), dtype=torch.long)              # image 1 without edges
    star = _compare(model, runner, tuple(inputs), threshold=0.0)
    chain = runner(as_model_data(example_inputs(60, 50, seed=6)), match_threshold=0.0)
    assert not torch.allclose(star["log_assignment"], chain["log_assignment"])


def test_the_threshold_is_an_input_and_too_few_keypoints_match_nothing(trained_like):
    model, path = trained_like
    runner = OnnxGNNMatcher(path)
    data = as_model_data(example_inputs(80, 70, seed=7))
    scores = runner(data, match_threshold=0.0)["matching_scores0"]
    cut = float(scores[scores > 0].median())
    kept = runner(data, match_threshold=cut)["matches0"]
    assert 0 < (kept >= 0).sum() < (scores > 0).sum()
    assert ((kept >= 0) == (scores > cut)).all()
    one = as_model_data(example_inputs(1, 30, seed=8))
    out = runner(one)
    assert out["matches0"].tolist() == [-1] and out["log_assignment"].shape == (2, 31)
    with pytest.raises(ValueError, match="single dustbin"):
        runner(data, size_dustbin=(20.0, 8.0))


def test_the_shipped_start_in_onnx_gives_the_pipeline_the_same_matches(tmp_path):
    from evaluation.sets import sample_image
    from matching.pipeline import MatchOptions, Matcher
    model = load_gnn_matcher("weights/gims_matcher.pt")
    path = tmp_path / "start.onnx"
    export_matcher(model, path)
    props = onnxruntime.InferenceSession(str(path)).get_modelmeta().custom_metadata_map
    assert float(props[META_THRESHOLD]) == model.config.match_threshold
    assert props[META_CARHYNET] == model.meta["carhynet_sha1"]
    runner = OnnxGNNMatcher(path)
    assert runner.config.match_threshold == model.config.match_threshold
    img = cv2.resize(sample_image("astronaut"), (320, 240), interpolation=cv2.INTER_AREA)
    H = np.array([[0.95, 0.08, 12.0], [-0.05, 1.02, 6.0], [1e-4, 0.0, 1.0]])
    warped = cv2.warpPerspective(img, H, (320, 240))
    opts = MatchOptions(method="dgims", max_keypoints=200)
    torch_matcher = Matcher(opts)
    onnx_matcher = Matcher(opts, carhynet=torch_matcher.carhynet, gnn=runner)
    f0, f1 = (torch_matcher.with_graph(torch_matcher.features(im, {}, [], name))
              for im, name in ((img, "image0"), (warped, "image1")))
    want, got = torch_matcher.match_features(f0, f1), onnx_matcher.match_features(f0, f1)
    assert (want.matches >= 0).sum() > 50
    np.testing.assert_array_equal(got.matches, want.matches)
    np.testing.assert_allclose(got.match_confidence, want.match_confidence, atol=1e-5)
    np.testing.assert_array_equal(got.inliers, want.inliers)


def test_export_cli_writes_and_checks_the_file_and_fails_in_one_line(tmp_path, capsys):
    out = tmp_path / "m.onnx"
    assert export_onnx.main(["--output", str(out)]) == 0
    printed = capsys.readouterr().out
    assert out.is_file() and "same matches as PyTorch" in printed
    assert not list(tmp_path.glob("*.partial"))
    assert export_onnx.main(["--output", str(tmp_path / "no" / "m.onnx")]) == 2
    assert export_onnx.main(["--weights", str(tmp_path / "empty"),
                             "--output", str(tmp_path / "x.onnx")]) == 2
    err = capsys.readouterr().err
    assert err.count("error:") == 2 and "Traceback" not in err
    assert not (tmp_path / "x.onnx").exists()
    for output in ("", str(tmp_path)):          # no file name: never the default path
        with pytest.raises(SystemExit):
            export_onnx.parse_args(["--output", output])
        assert "give the path of the .onnx file" in capsys.readouterr().err


def test_a_file_that_fails_its_check_never_replaces_the_earlier_one(tmp_path, monkeypatch, capsys):
    """The export went into place before onnxruntime checked it: without onnxruntime, or with
    matches that differ, an unchecked file had replaced a checked one."""
    save_gnn_matcher(GNNMatcher({"attention_layers": ("self", "cross")}), tmp_path / "m.pt", {})
    out = tmp_path / "m.onnx"
    out.write_bytes(b"an earlier, checked file")

    def differs(matcher, path):
        raise RuntimeError(f"{path}: onnxruntime's matches differ from PyTorch's")
    monkeypatch.setattr(export_onnx, "check_file", differs)
    assert export_onnx.main(["--weights", str(tmp_path / "m.pt"), "--output", str(out)]) == 2
    assert "matches differ" in capsys.readouterr().err
    assert out.read_bytes() == b"an earlier, checked file"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx", "m.pt"]


def test_a_matcher_file_with_missing_or_misshapen_weights_is_one_line(tmp_path):
    """Not torch's key-by-key report (3 kB on its own lines for a part of a file)."""
    matcher = GNNMatcher(dict(attention_layers=["self", "cross"]))
    save_gnn_matcher(matcher, tmp_path / "m.pt", {})
    ckpt = torch.load(tmp_path / "m.pt")
    for name, change in (("missing", lambda m: m.pop("final_proj.bias")),
                         ("misshapen", lambda m: m.update({"final_proj.bias": torch.zeros(3)}))):
        broken = {**ckpt, "model": dict(ckpt["model"])}
        change(broken["model"])
        torch.save(broken, tmp_path / f"{name}.pt")
        with pytest.raises(ValueError) as info:
            load_gnn_matcher(tmp_path / f"{name}.pt")
        assert "\n" not in str(info.value) and f"{name}.pt" in str(info.value)
        assert "final_proj.bias" in str(info.value)


def test_match_cli_refuses_onnx_for_descriptor_methods_and_bad_files(tmp_path, capsys):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    assert match.main(["--onnx", str(bad)]) == 2
    assert match.main(["--onnx", str(tmp_path / "missing.onnx")]) == 2
    assert match.main(["--onnx", str(bad), "--method", "ssn"]) == 2
    err = capsys.readouterr().err
    assert "cannot read ONNX matcher" in err and "not found" in err and "--method gims" in err
    assert "Traceback" not in err

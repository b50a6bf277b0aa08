"""Bad input to the training-side benchmark scripts is one line on stderr and exit 2.

matcher_lr_probe, weight_interpolation, encoder_size_response and mutation_check: bad flags,
files that are missing, empty, cut off or of the wrong kind, and outputs that cannot be
written are refused before the work (drawing pairs, validating) starts.
"""
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmark_scripts import load_benchmark

ROOT = Path(__file__).resolve().parent.parent
_benchmark = load_benchmark


def refusal(call, capsys) -> str:
    """stderr of ``call()``, which must refuse: SystemExit 2 (the parser) or return 2, one
    line starting 'error: ', nothing on stdout."""
    try:
        rc = call()
    except SystemExit as exc:
        rc = exc.code
    assert rc == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.count("\n") == 1 and captured.err.startswith("error: "), captured.err
    return captured.err


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory) -> Path:
    """empty.pt, x.pt (text), trunc.pt (a cut torch file), folder/, file.txt."""
    root = tmp_path_factory.mktemp("bad")
    (root / "empty.pt").write_bytes(b"")
    (root / "x.pt").write_text("hello\n")
    torch.save({"model": {"w": torch.zeros(1000)}}, root / "whole.pt")
    (root / "trunc.pt").write_bytes((root / "whole.pt").read_bytes()[:1000])
    (root / "folder").mkdir()
    (root / "file.txt").write_text("x\n")
    return root


# ---- matcher_lr_probe ----------------------------------------------------------------------

LR_PROBE_FLAGS = [
    (["--pairs", "0"], "--pairs must be >= 1"),
    (["--pairs", "-1"], "--pairs must be >= 1"),
    (["--train_pairs", "0"], "--train_pairs must be >= 1"),
    (["--eval_every", "0"], "--eval_every must be >= 1"),
    (["--keypoints", "-1"], "--keypoints must be >= 2"),
    (["--keypoints", "0"], "--keypoints must be >= 2"),
    (["--steps", "0"], "--steps must be >= 1"),
    (["--steps", "-1"], "--steps must be >= 1"),
    (["--lrs", "nan"], "--lrs: each value must be > 0"),
    (["--lrs", "-1"], "--lrs: each value must be > 0"),
    (["--etas", "nan"], "--etas: each value must be > 0"),
    (["--optimizers", "adam:nan"], "learning rate after ':'"),
    (["--optimizers", "adam:-1"], "learning rate after ':'"),
    (["--optimizers", "sgd:abc"], "learning rate after ':'"),
    (["--optimizers", "adam"], "learning rate after ':'"),
    (["--optimizers", "bogus:1e-5"], "the optimiser is one of adam"),
    (["--line_search", "bogus"], "invalid choice: 'bogus'"),
    (["--line_search", "all", "--checkpoints", "x.pt"], "--checkpoints cannot be combined"),
    (["--pair_cache", "x.pt"], "--pair_cache is used by --line_search"),
]


@pytest.mark.parametrize("argv, fragment", LR_PROBE_FLAGS)
def test_lr_probe_bad_flags(argv, fragment, capsys):
    probe = _benchmark("matcher_lr_probe")
    assert fragment in refusal(lambda: probe.parse_args(argv), capsys)


def _pair_cache(path: Path, count: int, keypoints: int) -> None:
    """A stand-in pair cache: the keys load_pair_cache looks at, arrays of ``keypoints``."""
    pair = {k: np.zeros((keypoints, 2), np.float32) for k in ("kpts0", "kpts1", "desc0", "desc1")}
    pair.update(graph0=None, graph1=None, gt0=np.zeros(keypoints), gt1=np.zeros(keypoints),
                size=(640, 480))
    torch.save([pair] * count, path)


@pytest.mark.parametrize("name, fragment", [
    ("empty.pt", "not a pair cache (truncated or not a torch file: EOFError)"),
    ("x.pt", "not a pair cache (truncated"),
    ("trunc.pt", "not a pair cache (truncated"),
    ("whole.pt", "not a pair cache of this script"),
    ("folder", "is a folder; give a file name"),
    ("file.txt/pc.pt", "a parent of it is a file"),
    ("two.pt", "holds 2 pairs, fewer than --pairs + --train_pairs = 8"),
    ("two128.pt", "holds pairs of up to 128 keypoints, not --keypoints 512"),
])
def test_lr_probe_bad_pair_cache(bad_files, tmp_path, name, fragment, capsys):
    _pair_cache(tmp_path / "two.pt", 2, 512)
    _pair_cache(tmp_path / "two128.pt", 8, 128)
    path = (tmp_path if name.startswith("two") else bad_files) / name
    # --data: an empty folder, so that code which drew pairs first would fail at once
    argv = ["--line_search", "bin_score", "--pairs", "3", "--train_pairs", "5",
            "--keypoints", "512", "--pair_cache", str(path), "--data", str(tmp_path)]
    probe = _benchmark("matcher_lr_probe")
    assert fragment in refusal(lambda: probe.main(argv), capsys)


@pytest.mark.parametrize("name, fragment", [
    ("missing.pt", "no checkpoint file there"),
    ("folder", "no checkpoint file there"),
    ("empty.pt", "cannot read weight file"),
    ("x.pt", "cannot read weight file"),
    ("trunc.pt", "cannot read weight file"),
    ("whole.pt", "not a complete GNN matcher"),      # another network's state (car_hynet.pt)
])
def test_lr_probe_bad_checkpoints_before_drawing(bad_files, tmp_path, name, fragment, capsys):
    argv = ["--checkpoints", str(bad_files / name), "--data", str(tmp_path)]
    probe = _benchmark("matcher_lr_probe")
    err = refusal(lambda: probe.main(argv), capsys)
    assert fragment in err and name in err


def test_lr_probe_bad_start_before_drawing(bad_files, tmp_path, capsys):
    probe = _benchmark("matcher_lr_probe")
    argv = ["--start", str(bad_files / "trunc.pt"), "--data", str(tmp_path)]
    assert "trunc.pt" in refusal(lambda: probe.main(argv), capsys)


# ---- weight_interpolation ------------------------------------------------------------------

def _interp_argv(tmp_path, *extra) -> list[str]:
    return ["--start", str(ROOT / "weights/gims_matcher.pt"),
            "--end", str(ROOT / "weights/gims_matcher.pt"), "--output", str(tmp_path / "i.jsonl"),
            "--data", str(tmp_path), "--carhynet_weights", str(ROOT / "weights"), *extra]


@pytest.mark.parametrize("extra, fragment", [
    (["--alphas", "nan"], "--alphas: each value must be finite"),
    (["--alphas", "0", "inf"], "--alphas: each value must be finite"),
    (["--val_seeds", "-1"], "--val_seeds: each value must be in [0, 2^32)"),
    (["--ransac_seeds", "-1"], "--ransac_seeds: each value must be in [0, 2^32)"),
    (["--val_keypoints", "-1"], "--val_keypoints must be >= 0"),
    (["--threads", "0"], "--threads must be in [1, "),
    (["--threads", "100000"], "--threads must be in [1, "),
    (["--val_pairs", "0"], "--val_pairs must be in [1, 50]"),
    (["--val_pairs", "-1"], "--val_pairs must be in [1, 50]"),
    (["--val_pairs", "51"], "--val_pairs must be in [1, 50]"),
    (["--data", "{bad}/missing"], "--data {bad}/missing is not a folder"),
    (["--data", "{bad}/file.txt"], "is not a folder"),
    (["--carhynet_weights", "{bad}/missing"], "--carhynet_weights {bad}/missing is not a folder"),
    (["--carhynet_weights", str(ROOT / "weights/car_hynet.pt")], "is not a folder"),
    (["--cache", "{bad}/file.txt"], "--cache {bad}/file.txt is a file, not a folder"),
    (["--output", "{bad}/folder"], "--output {bad}/folder is a folder"),
    (["--output", "{bad}/file.txt/i.jsonl"], "a parent of it is a file"),
])
def test_weight_interpolation_bad_flags(bad_files, tmp_path, extra, fragment, capsys):
    interp = _benchmark("weight_interpolation")
    argv = _interp_argv(tmp_path, *(a.format(bad=bad_files) for a in extra))
    # main: the folders are checked after the two weight files, before the validation
    assert fragment.format(bad=bad_files) in refusal(lambda: interp.main(argv), capsys)


@pytest.mark.parametrize("name, fragment", [
    ("empty.pt", "cannot read weight file"),
    ("x.pt", "cannot read weight file"),
    ("trunc.pt", "cannot read weight file"),
    ("folder", "no weight file or checkpoint there"),
])
def test_weight_interpolation_bad_end(bad_files, tmp_path, name, fragment, capsys):
    interp = _benchmark("weight_interpolation")
    argv = _interp_argv(tmp_path, "--end", str(bad_files / name))
    err = refusal(lambda: interp.main(argv), capsys)
    assert fragment in err and name in err
    assert not (tmp_path / "i.jsonl").exists()


# ---- encoder_size_response -----------------------------------------------------------------

@pytest.mark.parametrize("sizes", [["nan"], ["inf"], ["3", "0"], ["-8"]])
def test_encoder_size_response_bad_sizes(bad_files, sizes, capsys):
    encoder = _benchmark("encoder_size_response")
    argv = [str(bad_files / "whole.pt"), "--sizes", *sizes]
    assert "--sizes: each value must be > 0 px and finite" in refusal(
        lambda: encoder.main(argv), capsys)


def test_encoder_size_response_bad_training_checkpoints(tmp_path, capsys):
    from models.gnn_matcher import GNNMatcher
    encoder = _benchmark("encoder_size_response")
    torch.save({"model_name": "gims", "args": {}}, tmp_path / "nomodel.pt")
    state = GNNMatcher().state_dict()
    del state["bin_score"]
    torch.save({"model_name": "gims", "args": {}, "model": state}, tmp_path / "badstate.pt")
    err = refusal(lambda: encoder.main([str(tmp_path / "nomodel.pt")]), capsys)
    assert "nomodel.pt: a gims training checkpoint without its 'model' state" in err
    err = refusal(lambda: encoder.main([str(tmp_path / "badstate.pt")]), capsys)
    assert "badstate.pt: not a complete GNN matcher" in err and "bin_score" in err


# ---- mutation_check ------------------------------------------------------------------------

def test_every_mutation_target_is_found_once_in_the_tree():
    mutation = _benchmark("mutation_check")
    for m in mutation.MUTATIONS:
        assert (ROOT / m.path).read_text().count(m.old) == 1, m.name
    assert mutation.stale_mutations() == []


def test_mutation_check_refuses_a_stale_mutation_before_copying(monkeypatch, capsys):
    mutation = _benchmark("mutation_check")
    stale = mutation.Mutation("gone", "training/loop.py", "no such text here", "", ())
    monkeypatch.setattr(mutation, "MUTATIONS", mutation.MUTATIONS + (stale,))
    monkeypatch.setattr(mutation, "copy_repository",
                        lambda target: pytest.fail("copied before checking the targets"))
    err = refusal(lambda: mutation.main([]), capsys)
    assert "mutation 'gone': target text found 0 times in training/loop.py" in err

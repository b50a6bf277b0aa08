"""The cached-pair and training-pair probes of benchmarks/ refuse bad input in one line, exit 2.

Flags are refused by the parser before any data is read (each argv also names data that does
not exist, so a flag let through fails the test instead of running); bad files are refused with
a message that names the file, not a traceback, and nothing is silently scored.
"""
import hashlib

import numpy as np
import pytest

from benchmark_scripts import load_benchmark


_benchmark = load_benchmark


def one_line(err: str, fragment: str) -> None:
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert fragment in err, err


def refusal(name: str, argv: list, capsys) -> str:
    """stderr of the script's parser refusing argv (SystemExit 2, nothing on stdout)."""
    mod = _benchmark(name)
    with pytest.raises(SystemExit) as exit_:
        getattr(mod, "parse_args", mod.main)(argv)
    assert exit_.value.code == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    return captured.err


NONE = "/nonexistent/bench_probe"          # data paths the parser must not get as far as
WHITEN = ["--train", NONE, "--cache", NONE, "--pairs", NONE]
DUSTBIN = ["--cache", NONE, "--pairs", NONE]
PROBE = ["--cache", NONE]
SWEEP = [NONE]

FLAGS = [
    ("descriptor_whitening", WHITEN + ["--train_pairs", "-1", "0.5:0"], "--train_pairs"),
    ("descriptor_whitening", WHITEN + ["--workers", "0", "0.5:0"], "--workers"),
    ("size_dustbin", DUSTBIN + ["--threshold", "-1", "20:8"], "--threshold must be in [0, 1)"),
    ("size_dustbin", DUSTBIN + ["--threshold", "nan", "20:8"], "--threshold"),
    ("size_dustbin", DUSTBIN + ["--threshold", "2", "20:8"], "--threshold"),
    ("size_dustbin", DUSTBIN + ["--workers", "-1", "20:8"], "--workers"),
    ("size_dustbin", DUSTBIN + ["nan:8"], "'nan:8'"),
    ("size_dustbin", DUSTBIN + ["20:nan"], "'20:nan'"),
    ("size_dustbin", DUSTBIN + ["inf:8"], "'inf:8'"),
    ("size_dustbin", DUSTBIN + ["20:inf"], "'20:inf'"),
    ("precision_by_scale", ["--cache", NONE, "--below", "0", "--", NONE], "--below"),
    ("precision_by_scale", ["--cache", NONE, "--below", "nan", "--", NONE], "--below"),
    ("gt_ceiling", ["--data", NONE, "--num_pairs", "0"], "--num_pairs must be >= 1"),
    ("gt_ceiling", ["--data", NONE, "--num_pairs", "-1"], "--num_pairs"),
    ("gt_ceiling", ["--data", NONE, "--keypoints", "-5"], "--keypoints"),
    ("gt_ceiling", ["--data", NONE, "--radii", "0"], "--radii"),
    ("gt_ceiling", ["--data", NONE, "--radii", "nan"], "--radii"),
    ("gt_ceiling", ["--data", NONE, "--radii", "inf"], "--radii"),
    ("training_graph_pruning", PROBE + ["--pairs", "-1"], "--pairs must be >= 1"),
    ("training_graph_pruning", PROBE + ["--max_keypoints", "0"], "--max_keypoints"),
    ("training_graph_pruning", PROBE + ["--max_keypoints", "-5"], "--max_keypoints"),
    ("training_graph_pruning", PROBE + ["--settings", "nan:2:7"], "'nan:2:7'"),
    ("memorisation_probe", PROBE + ["--near_miss_weight", "nan"], "--near_miss_weight"),
    ("memorisation_probe", PROBE + ["--clip_grad", "0"], "--clip_grad must be > 0"),
    ("memorisation_probe", PROBE + ["--clip_grad", "-1"], "--clip_grad"),
    ("memorisation_probe", PROBE + ["--clip_grad", "nan"], "--clip_grad"),
    ("memorisation_probe", PROBE + ["--positive_px", "0"], "--positive_px"),
    ("memorisation_probe", PROBE + ["--positive_px", "nan"], "--positive_px"),
    ("memorisation_probe", PROBE + ["--threshold", "nan"], "--threshold"),
    ("memorisation_probe", PROBE + ["--threshold", "-1"], "--threshold"),
    ("memorisation_probe", PROBE + ["--threshold", "2"], "--threshold"),
    ("memorisation_probe", PROBE + ["--group_lr", "sage=nan"], "sage=nan"),
    ("memorisation_probe", PROBE + ["--graph_params", "15", "2", "7.9"], "theta must be a whole"),
    ("memorisation_probe", PROBE + ["--graph_params", "nan", "2", "7"], "beta must be > 0"),
    ("memorisation_probe", PROBE + ["--threads", "100000"], "--threads"),
    ("memorisation_probe", PROBE + ["--seed", "-1"], "--seed"),
    ("refinement_sweep", SWEEP + ["--set", "bogus"], "invalid choice: 'bogus'"),
    ("refinement_sweep", SWEEP + ["--seed", "-1"], "--seed"),
    ("refinement_sweep", SWEEP + ["--search", "-2"], "--search"),
    ("refinement_sweep", SWEEP + ["--search", "0"], "--search"),
    ("refinement_sweep", SWEEP + ["--radius", "-1"], "--radius"),
    ("refinement_sweep", SWEEP + ["--radius", "0"], "--radius"),
    ("refinement_sweep", SWEEP + ["--radius", "1000"], "--radius: each value must be in [1,"),
    ("refinement_sweep", SWEEP + ["--iterations", "0"], "--iterations"),
    ("refinement_sweep", SWEEP + ["--iterations", "-1"], "--iterations"),
    ("refinement_sweep", SWEEP + ["--methods", ""], "--methods"),
]


@pytest.mark.parametrize("name, argv, fragment", FLAGS)
def test_bad_flags_are_one_line_refusals(name, argv, fragment, capsys):
    one_line(refusal(name, argv, capsys), fragment)


def test_an_unusable_log_path_is_refused_before_the_epochs(tmp_path, capsys):
    (tmp_path / "file.txt").write_text("")
    for log, fragment in [(tmp_path, "is a folder"),
                          (tmp_path / "file.txt" / "m.jsonl", "a parent of it is a file")]:
        one_line(refusal("memorisation_probe", PROBE + ["--log", str(log)], capsys), fragment)


# ---- bad files ----------------------------------------------------------------------------

def _weights(tmp_path):
    """A --carhynet_weights folder and the stamp train.py's pair cache gives its pairs."""
    folder = tmp_path / "weights"
    folder.mkdir()
    (folder / "car_hynet.pt").write_bytes(b"not a network, only its sha1 matters here")
    return folder, hashlib.sha1((folder / "car_hynet.pt").read_bytes()).hexdigest()[:12]


def _training_pair(path, stamp, dim=128, gt=True, full=True):
    rng = np.random.default_rng(0)
    record = dict(desc0=rng.normal(size=(20, dim)).astype(np.float16),
                  desc1=rng.normal(size=(20, dim)).astype(np.float16),
                  gt0=np.arange(20) if gt else np.full(20, -1), desc_carhynet=np.array(stamp))
    if full:
        record.update(H=np.eye(3), size=np.array([64, 48], np.int32),
                      kpts0=rng.uniform(0, 48, (20, 2)).astype(np.float32),
                      kpts1=rng.uniform(0, 48, (20, 2)).astype(np.float32))
    np.savez(path, **record)


@pytest.mark.parametrize("kind, fragment", [
    ("cut", "unreadable cached training pair"),
    ("nodesc", "no desc0, desc1"),
    ("d64", "want (N, 128)"),
    ("nogt", "no true correspondence"),
])
def test_whitening_refuses_training_pairs_it_cannot_fit_on(tmp_path, kind, fragment):
    whitening = _benchmark("descriptor_whitening")
    stamp = "0123456789ab"
    path = tmp_path / "p.npz"
    if kind == "cut":
        path.write_bytes(b"PK\x03")
    elif kind == "nodesc":
        np.savez(path, gt0=np.arange(3), desc_carhynet=np.array(stamp))
    else:
        _training_pair(path, stamp, dim=64 if kind == "d64" else 128, gt=kind != "nogt")
    with pytest.raises(ValueError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        whitening.training_correspondences(tmp_path, stamp, 10)


@pytest.mark.parametrize("name", ["memorisation_probe", "training_graph_pruning"])
@pytest.mark.parametrize("kind, fragment", [("cut", "unreadable cached"),
                                            ("keys", "not a cached training pair (no H, size")])
def test_training_pair_probes_name_the_bad_cached_pair(tmp_path, capsys, name, kind, fragment):
    weights, stamp = _weights(tmp_path)
    cache = tmp_path / "cache"
    cache.mkdir()
    for i in range(3):
        _training_pair(cache / f"{i:06d}.npz", stamp)
    if kind == "cut":
        (cache / "000001.npz").write_bytes((cache / "000001.npz").read_bytes()[:3000])
    else:
        _training_pair(cache / "000001.npz", stamp, full=False)
    argv = ["--cache", str(cache)] + (
        ["--carhynet_weights", str(weights), "--train_pairs", "2", "--unseen_pairs", "1",
         "--epochs", "1", "--keypoints", "16"] if name == "memorisation_probe"
        else ["--pairs", "3", "--max_keypoints", "16"])
    assert _benchmark(name).main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    one_line(captured.err, fragment)
    assert "000001.npz" in captured.err


def _prediction(path, n=12, **changes):
    rng = np.random.default_rng(1)
    record = dict(keypoints0=rng.uniform(0, 60, (n, 2)).astype(np.float32),
                  keypoints1=rng.uniform(0, 60, (n, 2)).astype(np.float32),
                  matches=np.arange(n), inliers=np.ones(n, bool), homography=np.eye(3),
                  H_true=np.eye(3), size0=np.array([64, 64]))
    record.update(changes)
    np.savez(path, **{k: v for k, v in record.items() if v is not None})
    return record


@pytest.mark.parametrize("changes, fragment", [
    (dict(matches=np.r_[np.arange(11), 99999]), "match index 99999 out of range"),
    (dict(matches=None), "not a cached prediction (no matches)"),
])
def test_precision_by_scale_names_a_bad_prediction(tmp_path, capsys, changes, fragment):
    pairs = tmp_path / "pairs"
    pairs.mkdir()
    record = _prediction(pairs / "p.npz", **changes)
    features = tmp_path / "cache" / "features" / "00"
    features.mkdir(parents=True)
    for k in ("keypoints0", "keypoints1"):
        np.savez(features / f"{k}.npz", xy=record[k], size=np.full(12, 4.0, np.float32))
    assert _benchmark("precision_by_scale").main(["--cache", str(tmp_path / "cache"),
                                                  f"x={pairs}"]) == 2
    one_line(capsys.readouterr().err, fragment)


@pytest.fixture(scope="module")
def sample_stem():
    from evaluation.sets import resolve_set
    return resolve_set("samples", None, 0).pairs[0].file_stem


@pytest.mark.parametrize("kind, fragment", [
    ("empty", "no cached m prediction"),           # no settings key at all
    ("other", "no cached m prediction"),           # predictions of pairs the set lacks
    ("cut", "unreadable prediction file"),
    ("nokeys", "not a cached prediction (no size0)"),
    ("seed", "true homography is not the one --set samples --seed 0"),
])
def test_refinement_sweep_refuses_predictions_it_cannot_score(tmp_path, capsys, sample_stem,
                                                              kind, fragment):
    key = tmp_path / "cache" / "predictions" / "m" / "k1"
    key.mkdir(parents=True)
    path = key / f"{(sample_stem if kind != 'other' else 'nosuchpair')}-0123.npz"
    if kind == "cut":
        path.write_bytes(b"PK\x03\x04")
    elif kind == "nokeys":
        _prediction(path, size0=None)
    elif kind in ("seed", "other"):
        _prediction(path)             # H_true the identity: no seed draws that warp
    else:
        key.rmdir()
    argv = [str(tmp_path), "--set", "samples", "--seed", "0", "--methods", "m"]
    assert _benchmark("refinement_sweep").main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    one_line(captured.err, fragment)

"""evaluate.py end to end on small runs: tables, figures, caches, sets, skips (no data needed)."""
import csv
import json
import subprocess
import sys
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

import evaluate
from evaluation.cache import FeatureCache, load_npz, prediction_settings
from evaluation.harness import PairRecord, summarize
from evaluation.latency import STAGES
from evaluation.sets import sample_image
from matching.pipeline import MatchOptions
from models.carhynet import CARHyNet
from models.gnn_matcher import GNNMatcher, save_gnn_matcher
from models.weights import save_carhynet
from processes import children, running

FAST = ["--max_keypoints", "256", "--no_progress"]


def run(*args) -> int:
    return evaluate.main([str(a) for a in args])


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def samples_run(tmp_path_factory):
    """One small samples run of every method (the default), only ssn having what it needs."""
    out = tmp_path_factory.mktemp("samples")
    empty = tmp_path_factory.mktemp("no_weights")
    rc = run("--set", "samples", "--weights", empty, "--limit", 2,
             "--pictures", 1, "--output", out, *FAST)
    return rc, out


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory):
    """Explicitly random CAR-HyNet and a small random GNNMatcher, saved for --weights."""
    folder = tmp_path_factory.mktemp("weights")
    torch.manual_seed(0)
    save_carhynet(CARHyNet(), folder / "car_hynet.pt")
    save_gnn_matcher(GNNMatcher(dict(attention_layers=["self", "cross"])),
                     folder / "gims_matcher.pt", {"note": "random, for tests"})
    return folder


def test_samples_run_writes_auc_table_figure_and_pictures(samples_run):
    rc, out = samples_run
    assert rc == 0
    md = (out / "auc.md").read_text()
    assert "| SSN | 2 |" in md and "Reference convention (failed pairs dropped)" in md
    rows = {r["method"]: r for r in read_csv(out / "auc.csv")}
    assert rows["ssn"]["status"] == "ok" and rows["ssn"]["pairs"] == "2"
    assert 0 <= float(rows["ssn"]["auc@25"]) <= 100 and float(rows["ssn"]["amn"]) > 0
    summary = json.loads((out / "auc.json").read_text())
    assert len(summary["methods"]["ssn"]["auc"]) == 3
    assert cv2.imread(str(out / "match_number.png")) is not None
    assert cv2.imread(str(out / "corner_error.png")) is not None
    assert "| method | precision % | recall % | matching score % | median corner error (px) |" in md
    assert 0 <= float(rows["ssn"]["precision"]) <= 100
    assert 0 < float(rows["ssn"]["recall"]) <= 100
    assert cv2.imread(str(out / "pictures" / "astronaut__ssn.png")) is not None
    assert cv2.imread(str(out / "pictures" / "astronaut__ssn__errors.png")) is not None
    per_pair = read_csv(out / "per_pair.csv")
    assert [r["pair"] for r in per_pair] == ["astronaut", "brick"]
    assert all(int(r["correct"]) <= int(r["matches"]) for r in per_pair)
    assert all(int(r["recalled"]) <= min(int(r["gt_pairs"]), int(r["correct"])) for r in per_pair)


def test_precision_recall_matching_score_and_median_are_per_pair():
    """Precision and matching score are averaged over pairs as SuperGlue's (a pair without
    matches scores 0), recall over the pairs with a true partner;
    the median error counts a failed pair as infinite; errored pairs are left out."""
    records = [PairRecord("a", "ssn", keypoints0=100, matches=10, correct=5, corner_error=1.0,
                          failed=False, gt_pairs=10, recalled=4),
               PairRecord("b", "ssn", keypoints0=50, matches=0, correct=0),
               PairRecord("c", "ssn", keypoints0=200, matches=40, correct=40, corner_error=3.0,
                          failed=False, gt_pairs=50, recalled=40),
               PairRecord("d", "ssn", keypoints0=10, matches=10, correct=0, error="Boom")]
    s = summarize(records)
    assert s["precision"] == pytest.approx((50 + 0 + 100) / 3)
    assert s["matching_score"] == pytest.approx((5 + 0 + 20) / 3)
    assert s["median_error"] == 3.0 and s["errors"] == 1
    assert s["recall"] == pytest.approx((40 + 80) / 2)      # b has no true partner: left out
    assert summarize(records[1:2])["median_error"] == float("inf")


def test_method_without_weights_is_reported_as_skipped(samples_run):
    rc, out = samples_run
    assert rc == 0
    rows = {r["method"]: r for r in read_csv(out / "auc.csv")}
    assert rows["gims"]["status"] == "skipped" and "not found" in rows["gims"]["skip_reason"]
    assert "GIMS skipped" in (out / "auc.md").read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary["methods"]) == ["ssn"] and "gims" in summary["skipped"]
    from training.provenance import code_version
    assert summary["code"] == code_version()        # the commit, or why there is none


def test_an_explicitly_requested_method_without_weights_is_an_error(tmp_path, capsys):
    assert run("--set", "samples", "--methods", "ssn,gims", "--weights", tmp_path,
               "--output", tmp_path / "out", *FAST) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "gims" in err and "not found" in err
    assert not (tmp_path / "out" / "auc.md").exists()


class ExplodingMatcher(torch.nn.Module):
    """A GNN matcher with a code bug: every call raises."""

    def __init__(self):
        super().__init__()
        self.config = GNNMatcher(dict(attention_layers=[])).config
        self.weight = torch.nn.Parameter(torch.zeros(1))

    def forward(self, data, match_threshold=None, size_dustbin=None):
        raise IndexError("index 7 is out of bounds for dimension 0 with size 3")


def test_a_crash_is_an_error_not_a_failed_pair(tmp_path, capsys, random_weights):
    nets = {"carhynet": None, "gnn": ExplodingMatcher()}
    args = ["--set", "samples", "--methods", "ssn,dgims", "--weights", random_weights,
            "--limit", 2, "--tables", "auc", *FAST]
    assert evaluate.main([str(a) for a in [*args, "--output", tmp_path / "a"]], nets) == 1
    err = capsys.readouterr().err
    assert "dgims on astronaut: IndexError: index 7" in err and "--keep_going" in err
    assert err.count("\n") == 1 and err.startswith("error: 2 pair(s) raised an exception")
    assert not (tmp_path / "a" / "auc.md").exists()
    per_pair = read_csv(tmp_path / "a" / "per_pair.csv")
    assert {r["error"] for r in per_pair if r["method"] == "dgims"} == {
        "IndexError: index 7 is out of bounds for dimension 0 with size 3"}
    # --keep_going tabulates: the errored pairs are errors, not failures, and not in the AUC
    assert evaluate.main([str(a) for a in [*args, "--output", tmp_path / "b", "--keep_going"]],
                         nets) == 0
    rows = {r["method"]: r for r in read_csv(tmp_path / "b" / "auc.csv")}
    assert rows["dgims"]["errors"] == "2" and rows["dgims"]["failed"] == "0"
    assert rows["dgims"]["pairs"] == "0" and rows["ssn"]["errors"] == "0"
    assert rows["ssn"]["pairs"] == "2"      # a method that ran nothing leaves ssn's pairs
    assert rows["dgims"]["status"] == "errored" and rows["ssn"]["status"] == "ok"


class FirstCallExplodes(torch.nn.Module):
    """A GNN matcher that raises on its first pair only, and matches nothing after."""

    def __init__(self):
        super().__init__()
        self.config = GNNMatcher(dict(attention_layers=[])).config
        self.weight = torch.nn.Parameter(torch.zeros(1))
        self.calls = 0

    def forward(self, data, match_threshold=None, size_dustbin=None):
        self.calls += 1
        if self.calls == 1:
            raise IndexError("index 7 is out of bounds")
        n, m = len(data["keypoints0"]), len(data["keypoints1"])
        none = torch.full((n,), -1), torch.full((m,), -1)
        return {"matches0": none[0], "matches1": none[1], "matching_scores0": torch.zeros(n),
                "matching_scores1": torch.zeros(m),
                "log_assignment": torch.full((n + 1, m + 1), -1e9)}


def test_keep_going_compares_every_method_on_the_same_pairs(tmp_path, random_weights):
    """A pair one method raised on is left out of every method's figures: dgims crashed on
    its first pair, so ssn's AUC is over the second pair only, like dgims'."""
    nets = {"carhynet": None, "gnn": FirstCallExplodes()}
    assert evaluate.main([str(a) for a in [
        "--set", "samples", "--methods", "ssn,dgims", "--weights", random_weights, "--limit", 2,
        "--tables", "auc", *FAST, "--output", tmp_path / "o", "--keep_going"]], nets) == 0
    rows = {r["method"]: r for r in read_csv(tmp_path / "o" / "auc.csv")}
    assert rows["dgims"]["errors"] == "1" and rows["dgims"]["pairs"] == "1"
    assert rows["ssn"]["errors"] == "0" and rows["ssn"]["pairs"] == "1"
    assert "1 pair(s) on which a method raised" in (tmp_path / "o" / "auc.md").read_text()
    assert len(read_csv(tmp_path / "o" / "per_pair.csv")) == 4     # every record is kept


def test_asking_only_for_methods_without_weights_is_an_error(tmp_path, capsys):
    assert run("--set", "samples", "--methods", "gims", "--weights", tmp_path,
               "--output", tmp_path / "out", *FAST) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "gims" in err and "not found" in err


@pytest.mark.parametrize("name, words", [
    ("coco-test", ["coco_test/", "cocodataset.org"]),
    ("rgbd-indoor", ["rgbd_indoor/", "dimlrgbd.github.io"]),
    ("rgbd-outdoor", ["rgbd_outdoor/", "dimlrgbd.github.io"]),
    ("oxford-affine", ["oxford-affine/<scene>/img1.ppm", "robots.ox.ac.uk/~vgg/research/affine"]),
])
def test_absent_set_is_one_line_and_exit_2(tmp_path, capsys, name, words):
    assert run("--set", name, "--data_root", tmp_path, "--methods", "ssn",
               "--output", tmp_path / "out") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ")
    assert all(w in err for w in words)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("flag", ["--latency_pair", "--cgm_pair", "--params_pair",
                                  "--picture_pairs"])
def test_a_misnamed_pair_is_refused_before_any_method_runs(tmp_path, capsys, flag):
    assert run("--set", "samples", "--methods", "ssn", flag, "-1",
               "--output", tmp_path / "out", *FAST) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: no pair named '-1'")
    assert not (tmp_path / "out" / "per_pair.csv").exists()     # no method ran


def test_absent_set_from_the_command_line_has_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "evaluate.py", "--set", "coco-test", "--data_root",
                           str(tmp_path)], capture_output=True, text=True,
                          cwd=evaluate.__file__.rsplit("/", 1)[0])
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_cache_reused_when_unchanged_and_invalidated_by_a_setting(tmp_path):
    out = tmp_path / "out"
    base = ["--set", "samples", "--methods", "ssn", "--limit", 1, "--output", out,
            "--tables", "auc", "--no_progress"]
    cached = lambda: json.loads((out / "summary.json").read_text())["cached"]["ssn"]  # noqa: E731
    assert run(*base, "--max_keypoints", 256) == 0 and cached() == 0
    files = list((out / "cache" / "predictions" / "ssn").rglob("*.npz"))
    assert len(files) == 1
    stamp = files[0].stat().st_mtime_ns
    # a protocol change (AUC thresholds) reuses the prediction
    assert run(*base, "--max_keypoints", 256, "--thresholds", "3,8") == 0 and cached() == 1
    assert files[0].stat().st_mtime_ns == stamp
    assert "AUC@8" in (out / "auc.md").read_text()
    # a changed setting computes afresh, under another key
    assert run(*base, "--max_keypoints", 128) == 0 and cached() == 0
    assert len(list((out / "cache" / "predictions" / "ssn").rglob("*.npz"))) == 2


def test_carhynet_feature_entries_name_their_network(tmp_path):
    """A CAR-HyNet entry holds its network's fingerprint, so a reader without the images can
    tell two networks' entries of one image apart; an entry written before that gets it when
    it is next read. SIFT entries hold none."""
    from features.sift import Keypoints
    image = np.arange(48 * 64, dtype=np.uint8).reshape(48, 64)
    kpts = Keypoints(np.zeros((3, 2), np.float32), np.ones(3, np.float32), np.zeros(3, np.float32),
                     np.ones(3, np.float32), np.zeros(3, np.int32))
    desc = np.eye(3, 128, dtype=np.float32)
    carhynet = dict(descriptor="carhynet", max_keypoints=3, initial_blur=True)
    sift = dict(descriptor="sift", max_keypoints=3)
    a, b = FeatureCache(tmp_path, "file:aaa"), FeatureCache(tmp_path, "file:bbb")
    a.save(image, carhynet, kpts, desc)
    b.save(image, carhynet, kpts, -desc)
    a.save(image, sift, kpts, desc)
    stamps = sorted(str(z.get("carhynet")) for z in map(load_npz, tmp_path.rglob("*.npz")))
    assert stamps == ["None", "file:aaa", "file:bbb"]
    path = a._path(a.key(image, carhynet))
    np.savez(path, xy=kpts.xy, size=kpts.size, angle=kpts.angle, response=kpts.response,
             octave=kpts.octave, descriptors=desc)                 # the old, unstamped format

    def read_only(*_):
        raise OSError("read-only file system")
    a.save, save = read_only, a.save
    _, got = a.load(image, carhynet)                                # still served, unstamped
    assert np.array_equal(got, desc) and "carhynet" not in load_npz(path)
    a.save = save
    _, got = a.load(image, carhynet)
    assert np.array_equal(got, desc) and str(load_npz(path)["carhynet"]) == "file:aaa"
    a.load(image, sift)
    assert "carhynet" not in load_npz(a._path(a.key(image, sift)))


def test_prediction_key_follows_the_settings_a_method_uses():
    opts = MatchOptions(method="gims", max_keypoints=256)
    key = lambda m, o: json.dumps(prediction_settings(m, o, "w"), sort_keys=True)  # noqa: E731
    assert key("gims", opts) != key("gims", replace(opts, beta=20.0))
    assert key("gims", opts) != key("gims", replace(opts, max_keypoints=128))
    assert key("ssn", opts) == key("ssn", replace(opts, beta=20.0))   # ssn builds no graph
    assert key("ssn", opts) != key("ssn", replace(opts, ratio=0.7))
    assert prediction_settings("gims", opts, "a") != prediction_settings("gims", opts, "b")
    # the refit after RANSAC: off leaves the key as it was before the option existed
    assert "refit_px" not in prediction_settings("ssn", opts, "w")["options"]
    assert key("ssn", opts) != key("ssn", replace(opts, refit_px=1.0))
    with pytest.raises(ValueError, match="refit_px"):
        replace(opts, refit_px=0.0).validate()
    # the sub-pixel refinement likewise: off keeps the old key, on is a new one
    assert "refine" not in prediction_settings("gims", opts, "w")["options"]
    assert key("gims", opts) != key("gims", replace(opts, refine=True))


def test_an_in_process_matchers_fingerprint_holds_its_config():
    """evaluate.main(argv, nets): two matchers with the same weights and another match
    threshold got one prediction-cache key, so the second reused the first's matches."""
    from common.fingerprints import state_fingerprint
    torch.manual_seed(0)
    a = GNNMatcher({"attention_layers": ["self", "cross"]})
    b = GNNMatcher({"attention_layers": ["self", "cross"]})
    b.load_state_dict(a.state_dict())
    assert state_fingerprint(a) == state_fingerprint(b)
    b.config.match_threshold = 0.02
    assert state_fingerprint(a) != state_fingerprint(b)
    assert state_fingerprint(CARHyNet()) != state_fingerprint(CARHyNet())   # random weights


@pytest.fixture
def fake_oxford(tmp_path):
    """<root>/oxford-affine/graf: a textured 320x240 photograph and five known warps of it."""
    img = cv2.resize(sample_image("astronaut"), (320, 240), interpolation=cv2.INTER_AREA)
    scene = tmp_path / "oxford-affine" / "graf"
    scene.mkdir(parents=True)
    cv2.imwrite(str(scene / "img1.png"), img)
    for k in range(2, 7):
        a, s = np.deg2rad(3.0 * (k - 1)), 1.0 + 0.03 * (k - 1)
        H = np.array([[s * np.cos(a), -s * np.sin(a), 8.0], [s * np.sin(a), s * np.cos(a), -4.0],
                      [1e-5 * k, 0.0, 1.0]])
        cv2.imwrite(str(scene / f"img{k}.png"), cv2.warpPerspective(img, H, (320, 240)))
        np.savetxt(scene / f"H1to{k}p", H * 2.0)   # unnormalised, as some Oxford files are
    return tmp_path


def test_oxford_set_on_a_fake_layout(fake_oxford, tmp_path):
    out = tmp_path / "out"
    assert run("--set", "oxford-affine", "--data_root", fake_oxford, "--methods", "ssn",
               "--output", out, "--pictures", 0, *FAST) == 0
    md = (out / "oxford.md").read_text()
    assert "## graf" in md and "1→6" in md and "SSN (paper) | 1069 | 464" in md
    rows = read_csv(out / "oxford.csv")
    assert [int(r["k"]) for r in rows] == [2, 3, 4, 5, 6]
    assert int(rows[0]["correct"]) > 20 and int(rows[0]["inliers"]) > 20
    assert rows[0]["paper"] == "1069"


def test_an_unreadable_dataset_image_is_one_line_before_any_method(fake_oxford, tmp_path,
                                                                     capsys):
    scene = fake_oxford / "oxford-affine" / "graf"
    out = tmp_path / "out"
    _, tiny = cv2.imencode(".png", np.zeros((3, 3, 3), np.uint8))
    for name, bad, words in (("img4.png", b"", "cannot read image"),      # empty
                             ("img5.png", 200, "cannot read image"),      # cut after its header
                             ("img6.png", tiny.tobytes(), "is 3x3 px")):
        data = (scene / name).read_bytes()
        (scene / name).write_bytes(data[:bad] if isinstance(bad, int) else bad)
        assert run("--set", "oxford-affine", "--data_root", fake_oxford, "--methods", "ssn",
                   "--output", out, *FAST) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and words in err and name in err, err
        assert not (out / "per_pair.csv").exists()
        (scene / name).write_bytes(data)


def test_latency_table_has_every_stage_column(tmp_path):
    out = tmp_path / "out"
    assert run("--set", "samples", "--methods", "ssn", "--limit", 1, "--tables", "latency",
               "--output", out, *FAST) == 0
    (row,) = read_csv(out / "latency.csv")
    assert set(STAGES) | {"kp1", "kp2", "inliers", "correct", "peak_rss_mib"} <= set(row)
    assert float(row["kd1"]) > 0 and float(row["total"]) > 0 and row["pg1"] == ""
    assert int(row["kp1"]) == 256 and float(row["peak_rss_mib"]) > 0
    md = (out / "latency.md").read_text()
    assert "| KD1 | PG1 | DG1 | GC1 | KD2 |" in md and "| GIMS | 0.172 |" in md

def test_latency_judges_refined_matches_as_the_pair_table_does(tmp_path):
    """Under --refine a match is judged at its refined image-1 end, in both tables (the
    latency table judged the keypoint it started from)."""
    out = tmp_path / "out"
    assert run("--set", "samples", "--methods", "ssn", "--limit", 1, "--tables",
               "auc,latency", "--refine", "--output", out, *FAST) == 0
    (latency,) = read_csv(out / "latency.csv")
    (pair,) = read_csv(out / "per_pair.csv")
    assert int(pair["correct"]) > 0          # (--limit 1: the latency pair is this one)
    assert int(latency["correct"]) == int(pair["correct"])


@pytest.mark.parametrize("args, stdin, says", [
    (["--help"], "", "run by evaluate.py"),
    ([], "not json", "is not JSON"),
])
def test_the_latency_child_run_by_hand_is_one_line(args, stdin, says):
    proc = subprocess.run([sys.executable, "-m", "evaluation.latency", *args], input=stdin,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert says in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert "Traceback" not in proc.stderr



def test_parameter_grid_on_a_tiny_grid(tmp_path, random_weights):
    out = tmp_path / "out"
    assert run("--set", "samples", "--limit", 1, "--tables", "params", "--weights",
               random_weights, "--grid_beta", "10,15", "--grid_alpha", 2, "--grid_theta", 7,
               "--output", out, "--max_keypoints", 128, "--no_progress") == 0
    rows = read_csv(out / "params.csv")
    assert [(float(r["beta"]), float(r["alpha"]), int(r["theta"])) for r in rows] == \
        [(10.0, 2.0, 7), (15.0, 2.0, 7)]
    assert all(r["error"] == "" and float(r["time_s"]) > 0 for r in rows)
    assert rows[1]["features_cached"] == "2"   # descriptors computed once, reused
    assert cv2.imread(str(out / "params.png")) is not None


def test_graph_comparison_figure(tmp_path):
    out = tmp_path / "out"
    assert run("--set", "samples", "--methods", "ssn", "--limit", 1, "--tables", "cgm",
               "--cgm_keypoints", 300, "--output", out, *FAST) == 0
    rows = read_csv(out / "cgm.csv")
    assert [r["letter"] for r in rows] == list("abcdefgh")
    assert rows[4]["components"] == "1" and rows[7]["isolated"] == "0"
    assert cv2.imread(str(out / "cgm.png")) is not None


def test_heldout_set_is_exactly_the_training_split_heldout(tmp_path):
    import cv2
    import numpy as np
    from datasets.errors import DatasetError
    from datasets.split import split_images
    from datasets.images import list_images
    from evaluation.sets import resolve_set
    rng = np.random.default_rng(0)
    for i in range(260):
        cv2.imwrite(str(tmp_path / f"im{i:03d}.png"), rng.integers(0, 255, (80, 96, 3), np.uint8))
    held = split_images(list_images(tmp_path).paths, heldout=200, val=50, seed=0)["heldout"]
    a = resolve_set("heldout", tmp_path, seed=3, count=20)
    b = resolve_set("heldout", tmp_path, seed=3, count=20)
    assert [p.name for p in a.pairs] == sorted(p.name for p in held)[:20]
    assert [p.H for p in a.pairs] == [p.H for p in b.pairs]          # seeded: identical
    with pytest.raises(DatasetError, match="--data_root .*missing does not exist; give"):
        resolve_set("heldout", tmp_path / "missing")                # a typo is named as one
    with pytest.raises(DatasetError, match="heldout: give --data_root as the images"):
        resolve_set("heldout", None)
    val = resolve_set("val", tmp_path, seed=0)                        # what settings are tuned on
    expected = split_images(list_images(tmp_path).paths, heldout=200, val=50, seed=0)["val"]
    assert [p.name for p in val.pairs] == sorted(p.name for p in expected)
    assert not {p.name for p in val.pairs} & {p.name for p in held}
    assert val.name == "val" and "validation" in val.description
    # a pair list chooses the pairs, but only among the part's images
    from evaluation.pairlists import PairEntry, write_pair_list
    listed = tmp_path / "list.txt"
    rotated = np.array([[-1.0, 0, 95], [0, -1.0, 79], [0, 0, 1]])
    write_pair_list(listed, [PairEntry(a.pairs[4].name, rotated), PairEntry(a.pairs[1].name, rotated)])
    chosen = resolve_set("heldout", tmp_path, pairs_file=listed)
    assert [p.name for p in chosen.pairs] == [a.pairs[4].name, a.pairs[1].name]
    assert all(np.allclose(np.reshape(p.H, (3, 3)), rotated) for p in chosen.pairs)
    with pytest.raises(DatasetError, match="not one of the 50 validation images"):
        resolve_set("val", tmp_path, pairs_file=listed)
    with pytest.raises(DatasetError, match="--pairs does not apply to --set graf"):
        resolve_set("graf", tmp_path, pairs_file=listed)


def test_auc_table_tests_the_agc_claim_gims_against_dgims(tmp_path, random_weights):
    """With both graph methods, the report pairs GIMS against D-GIMS (the paper's AGC claim)
    on the pairs both ran; without both, auc.json says null."""
    out = tmp_path / "out"
    assert run("--set", "samples", "--methods", "dgims,gims", "--weights", random_weights,
               "--limit", 2, "--tables", "auc", "--output", out, *FAST) == 0
    md = (out / "auc.md").read_text()
    assert "GIMS minus D-GIMS (the paper's claim for AGC" in md
    result = json.loads((out / "auc.json").read_text())
    agc, summary = result["gims_minus_dgims"], result["methods"]
    assert agc["n_pairs"] == 2 and agc["low"] <= agc["high"]
    assert agc["difference"] == pytest.approx(summary["gims"]["auc"][0] - summary["dgims"]["auc"][0])
    assert run("--set", "samples", "--methods", "ssn", "--limit", 1, "--tables", "auc",
               "--output", tmp_path / "ssn", *FAST) == 0
    assert json.loads((tmp_path / "ssn" / "auc.json").read_text())["gims_minus_dgims"] is None
    assert "claim for AGC" not in (tmp_path / "ssn" / "auc.md").read_text()


def test_auc_table_says_how_sure_each_difference_against_ssn_is(tmp_path, random_weights):
    out = tmp_path / "out"
    assert run("--set", "samples", "--methods", "ssn,scn", "--weights", random_weights,
               "--limit", 2, "--tables", "auc", "--output", out, *FAST) == 0
    md = (out / "auc.md").read_text()
    assert "paired-bootstrap interval" in md and "| SCN |" in md.split("paired-bootstrap")[1]
    diff = json.loads((out / "auc.json").read_text())["differences"]["scn"]
    summary = json.loads((out / "auc.json").read_text())["methods"]
    expected = summary["scn"]["auc"][0] - summary["ssn"]["auc"][0]
    assert diff["n_pairs"] == 2 and diff["difference"] == pytest.approx(expected)
    assert diff["low"] <= diff["high"]


def test_reused_features_mark_the_time_column_and_a_rerun_removes_stale_tables(
        tmp_path, random_weights, monkeypatch):
    """dgims takes scn's cached CAR-HyNet features, so its s/pair leaves out the descriptors:
    the table marks it. A rerun into the folder with fewer methods leaves none of the first
    run's tables or pictures behind."""
    out = tmp_path / "out"
    assert run("--set", "samples", "--methods", "scn,dgims", "--weights", random_weights,
               "--limit", 1, "--pictures", 1, "--output", out, *FAST) == 0
    md = (out / "auc.md").read_text()
    assert "features of some pairs came from the feature cache" in md
    rows = {r["method"]: r for r in read_csv(out / "auc.csv")}
    assert rows["dgims"]["features_reused"] == "1" and rows["scn"]["features_reused"] == "0"
    assert any("dgims" in p.name for p in (out / "pictures").iterdir())
    (out / "latency.md").write_text("kept: not a prediction table")
    assert run("--set", "samples", "--methods", "ssn", "--limit", 1, "--tables", "auc",
               "--output", out, *FAST) == 0
    assert "D-GIMS" not in (out / "auc.md").read_text()
    assert not any("dgims" in p.name for p in (out / "pictures").iterdir())
    assert (out / "latency.md").read_text() == "kept: not a prediction table"
    listed = json.loads((out / "summary.json").read_text())["outputs"]
    assert not any(name.startswith("pictures/") for name in listed)


@pytest.mark.parametrize("flags, says", [
    (["--weights", "/nonexistent/weights"], "no such folder"),
    (["--methods", "ssn,scn,ssn"], "--methods lists ssn more than once"),
    (["--pairs", "list.txt", "--num_pairs", "5"], "a --pairs list is used whole"),
])
def test_flags_that_would_quietly_change_the_run_are_refused(capsys, flags, says):
    with pytest.raises(SystemExit) as exc:
        evaluate.parse_args(["--set", "samples", *flags])
    assert exc.value.code == 2 and says in capsys.readouterr().err


def test_the_latency_child_reads_relative_paths_and_trusted_weights_as_the_parent_does(
        tmp_path, random_weights, monkeypatch):
    """The child runs in the repository: a relative --weights used to name another folder
    there (every row failed, exit 0). A failed row now makes the exit status 2."""
    import shutil
    shutil.copytree(random_weights, tmp_path / "w")
    monkeypatch.chdir(tmp_path)
    assert run("--set", "samples", "--methods", "ssn,scn", "--weights", "w", "--limit", 1,
               "--tables", "latency", "--output", "out", *FAST) == 0
    rows = {r["method"]: r for r in read_csv(tmp_path / "out" / "latency.csv")}
    assert float(rows["scn"]["total"]) > 0 and not rows["scn"].get("error")
    from evaluation import latency
    from evaluation.harness import MethodSpec
    monkeypatch.setattr(latency, "measure_in_subprocess",
                        lambda *a, **k: (_ for _ in ()).throw(RuntimeError("boom")))
    assert run("--set", "samples", "--methods", "ssn", "--limit", 1, "--tables", "latency",
               "--output", "out2", *FAST) == 2
    request = json.loads(latency._request(
        evaluate.resolve_set("samples", None, 0, None, None, (800, 600), None).pairs[0],
        MethodSpec("scn", "x", weights_dir="w", trust_checkpoint=True),
        MatchOptions(method="scn"), 0, 3.0))
    assert request["trust_checkpoint"] is True and request["weights_dir"] == str(tmp_path / "w")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_sigterm_stops_the_worker_pool_with_the_run(tmp_path):
    """kill -TERM (timeout's, a scheduler's) killed the main process at once: its pool workers
    ran on, orphaned, and each printed a BrokenPipeError traceback."""
    import signal
    import time
    proc = subprocess.Popen([sys.executable, "evaluate.py", "--set", "samples", "--methods", "ssn",
                             "--max_keypoints", "2048", "--workers", "2", "--no_progress",
                             "--tables", "auc", "--output", str(tmp_path / "out")],
                            cwd=evaluate.__file__.rsplit("/", 1)[0], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 60
    while len(children(proc.pid)) < 3 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)          # the pool's two workers and multiprocessing's resource tracker
    workers = children(proc.pid)
    assert len(workers) >= 3, "the pool never started"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and err.strip().splitlines()[-1] == "interrupted", err
    assert "Traceback" not in err
    deadline = time.monotonic() + 10
    while any(map(running, workers)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(map(running, workers))


def _photo_folder(root, names):
    folder = root / "rgbd_indoor"
    folder.mkdir(parents=True)
    for i, name in enumerate(names):
        img = np.random.default_rng(i).integers(0, 256, (90, 120, 3), np.uint8)
        assert cv2.imwrite(str(folder / name), img)
    return folder


def test_a_short_list_set_says_how_many_pairs_it_drew_and_names_what_it_left_out(tmp_path):
    """5 images with --num_pairs 50 ran 5 pairs, and an unreadable one was skipped unnamed:
    beside the paper's 1,000-pair figures, a short set must say so."""
    from evaluation.sets import resolve_set
    folder = _photo_folder(tmp_path, [f"img{i}.png" for i in range(5)])
    (folder / "img9.png").write_bytes(b"")
    s = resolve_set("rgbd-indoor", tmp_path, seed=0, count=50)
    assert len(s.pairs) == 5
    assert f"50 pairs asked for, and {folder} holds 5 readable images: 5 pairs" in s.notes
    assert "1 unreadable files left out: img9.png" in s.notes


def test_a_found_pair_list_with_num_pairs_or_a_path_outside_the_set_is_refused(tmp_path):
    from datasets.errors import DatasetError
    from evaluation.pairlists import PairEntry, write_pair_list
    from evaluation.sets import resolve_set
    folder = _photo_folder(tmp_path, ["a.png", "b.png"])
    write_pair_list(tmp_path / "rgbd_indoor_homo.txt", [PairEntry("a.png", np.eye(3))])
    with pytest.raises(DatasetError, match="--num_pairs draws a pair list, and .*"
                                           "rgbd_indoor_homo.txt is one; it is used whole"):
        resolve_set("rgbd-indoor", tmp_path, seed=0, count=2)       # it was ignored
    assert len(resolve_set("rgbd-indoor", tmp_path, seed=0).pairs) == 1
    write_pair_list(tmp_path / "rgbd_indoor_homo.txt",
                    [PairEntry(str(folder / "a.png"), np.eye(3))])   # read from anywhere
    with pytest.raises(DatasetError, match="pair list names must be file names in"):
        resolve_set("rgbd-indoor", tmp_path, seed=0)


@pytest.mark.parametrize("args, says", [
    (["--set", "samples", "--num_pairs", "3"], "--set samples has its own (--limit N"),
    (["--set", "hpatches", "--num_pairs", "3"], "--set hpatches has its own"),
    (["--set", "samples", "--output", "{file}"], "--output {file} is a file, not a folder"),
    (["--set", "samples", "--cache_dir", "{file}"], "--cache_dir {file} is a file, not a folder")])
def test_flags_that_would_be_ignored_or_fail_late_are_refused_up_front(tmp_path, capsys, args,
                                                                       says):
    afile = tmp_path / "afile"
    afile.write_text("x")
    args = [a.replace("{file}", str(afile)) for a in args]
    with pytest.raises(SystemExit) as exc:
        evaluate.parse_args(args + ["--methods", "ssn"])
    assert exc.value.code == 2
    assert says.replace("{file}", str(afile)) in capsys.readouterr().err


def test_tables_name_the_correct_threshold_they_were_counted_at(tmp_path):
    """The Oxford and latency tables and the match-number figure said '< 3 px' under
    --correct_threshold 1."""
    from evaluation import figures, report
    rec = PairRecord("bark-1to2", "ssn", "bark", 2, inliers=10, correct=5)
    text = report.oxford_report({"ssn": [rec]}, {}, tmp_path, correct_threshold=1.0)
    assert "GT-correct matches (< 1 px under the dataset's H)" in text
    row = dict(method="ssn", kp1=1, kp2=1, matches=1, inliers=1, correct=1, peak_rss_mib=1.0,
               match_rss_mib=1.0, memory_scope="own process")
    assert "GT-correct matches (< 1 px)" in report.latency_report([row], "p", "cpu", {},
                                                                  tmp_path, 1.0)
    from matplotlib.axes import Axes
    labels = []
    original = Axes.set_ylabel
    Axes.set_ylabel = lambda ax, text, *a, **k: labels.append(text) or original(ax, text, *a, **k)
    try:
        figures.plot_match_numbers({"ssn": [rec]}, tmp_path / "mn.png", "t", correct_threshold=1.0)
    finally:
        Axes.set_ylabel = original
    assert "GT-correct matches (< 1 px)" in labels


def test_features_described_off_the_cpu_have_cache_keys_of_their_own():
    """On a GPU the patches are cut by grid_sample (up to 0.008 from OpenCV's): a CPU run's
    cached CAR-HyNet features were read by a CUDA run, and the reverse."""
    from dataclasses import replace as with_
    from matching.pipeline import Matcher
    matcher = Matcher(MatchOptions(method="scn"), carhynet=CARHyNet())
    cpu = matcher.descriptor_settings()
    assert "patch_sampler" not in cpu                     # CPU keys as they always were
    matcher.opts = with_(matcher.opts, device="cuda:0")
    assert matcher.descriptor_settings() == {**cpu, "patch_sampler": "torch"}


def test_an_output_folder_nothing_can_be_written_in_is_refused_before_any_pair(capsys):
    """/proc takes no new file, for root too: per_pair.csv failed after every pair had run."""
    with pytest.raises(SystemExit) as exc:
        evaluate.parse_args(["--set", "samples", "--output", "/proc/gims_test"])
    assert exc.value.code == 2 and "cannot write in /proc" in capsys.readouterr().err


def test_the_ransac_threshold_is_a_flag_keyed_and_said(tmp_path, capsys):
    """--ransac_threshold (glue-factory's HPatches rows use other thresholds than the paper's
    3 px): the predictions are another cache entry, and auc.md says so."""
    out = tmp_path / "o"
    assert run("--set", "samples", "--methods", "ssn", "--limit", 1, "--tables", "auc",
               "--output", out, "--ransac_threshold", 1, *FAST) == 0
    md = (out / "auc.md").read_text()
    assert "Homography by RANSAC (1 px)" in md and "inlier threshold 1 px instead of 3" in md
    (settings,) = (out / "cache" / "predictions" / "ssn").glob("*/settings.json")
    assert json.loads(settings.read_text())["options"]["ransac_threshold"] == 1.0
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:      # refused by the parser (matching.flags)
        run("--set", "samples", "--methods", "ssn", "--output", out, "--ransac_threshold", 0,
            *FAST)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--ransac_threshold must be > 0 and finite, got 0" in err and err.count("\n") == 1

"""training/device_run.py: pack the training split, a CPU dry run of the device run, join."""
import json
import shutil

import cv2
import pytest
import torch

from datasets.split import split_images
from datasets.images import list_images
from models.gnn_matcher import load_gnn_matcher
from training import device_run
from training.device import pack as device_pack, pairs as device_pairs, parts as device_parts
from training.device import steps as device_steps


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """Eight textured photographs: seven 200x150 crops and one 1280x960 image."""
    from skimage import data
    folder = tmp_path_factory.mktemp("photos")
    sources = [data.astronaut(), data.coffee(), data.chelsea(), data.rocket()]
    for k, img in enumerate(sources * 2):
        bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        size = (1280, 960) if k == 7 else (200, 150)
        crop = bgr[(k // 4) * 100:, :]
        cv2.imwrite(str(folder / f"img{k}.png"), cv2.resize(crop, size))
    return folder


def test_pack_takes_only_training_images_and_never_upsamples(photos, tmp_path):
    out = tmp_path / "packed"
    manifest = device_pack.pack(str(photos), out, max_mib=50, seed=0, heldout=1, val=1,
                               split_seed=0, quality=90)
    split = split_images(list_images(photos).paths, 1, 1, 0)
    sources = {f["source"] for f in manifest["files"]}
    assert sources == {p.name for p in split["train"]} and manifest["packed"] == 6
    assert not sources & {p.name for p in split["heldout"] + split["val"]}
    assert json.loads((out / "manifest.json").read_text()) == manifest
    for f in manifest["files"]:
        h, w = cv2.imread(str(out / f["file"])).shape[:2]
        if f["source"] == "img7.png":
            assert (w, h) == (640, 480)      # shrunk to just cover 640x480
        else:
            assert (w, h) == (200, 150)      # small images are never enlarged
    # a byte budget stops the packing; a second pack replaces the folder
    small = device_pack.pack(str(photos), out, max_mib=0.02, seed=0, heldout=1, val=1,
                            split_seed=0, quality=90)
    assert small["packed"] < 6 and len(list(out.glob("*.jpg"))) == small["packed"]


@pytest.fixture(scope="module")
def packed(photos, tmp_path_factory):
    """The training images of ``photos`` packed for a device run (the only --data it takes)."""
    out = tmp_path_factory.mktemp("pack") / "pack"
    device_pack.pack(str(photos), out, max_mib=30, seed=0, heldout=1, val=1, split_seed=0,
                    quality=90)
    return out


def test_train_takes_a_pack_only(photos, random_carhynet_dir, tmp_path, capsys):
    """A plain folder trained on every image of it, the held-out and validation ones too."""
    assert device_run.main(train_argv(photos, tmp_path / "out", "--carhynet_weights",
                                      str(random_carhynet_dir))) == 2
    assert "is not a pack (no manifest.json)" in one_line_error(capsys)
    assert not (tmp_path / "out").exists()


def test_dry_run_on_cpu_trains_probes_and_joins(packed, random_carhynet_dir, tmp_path, capsys):
    from common.fingerprints import file_sha1
    from models.carhynet import CARHyNet
    from models.gnn_matcher import GNNMatcher, save_gnn_matcher
    from models.matcher_init import DEFAULT_SCALE, descriptor_preserving_init_
    from models.weights import save_carhynet
    start = GNNMatcher({"match_threshold": 0.02})    # the shipped start's threshold
    descriptor_preserving_init_(start, DEFAULT_SCALE)
    init = tmp_path / "init.pt"
    save_gnn_matcher(start, init)
    out = tmp_path / "out"
    rc = device_run.main(["train", "--data", str(packed), "--out", str(out), "--device", "cpu",
                          "--workers", "1", "--init", str(init),
                          "--carhynet_weights", str(random_carhynet_dir), "--size", "160", "120",
                          "--max_keypoints", "64", "--max_steps", "4", "--pairs_per_step", "2",
                          "--probe_pairs", "1", "--probe_every", "2", "--log_every", "1",
                          "--lr", "1e-3", "--pos_weight", "1", "--neg_weight", "0.45",
                          "--minutes", "30"])   # stops at --max_steps
    assert rc == 0
    records = [json.loads(line) for line in open(out / "log.jsonl")]
    probes = [r for r in records if r.get("event") == "probe"]
    assert [r["step"] for r in probes] == [0, 2, 4]
    assert all(r["probe_loss"] > 0 for r in probes)        # a real loss, not a skipped pair
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 4 and summary["fresh_pairs"] >= 1 and summary["error"] is None
    parts = sorted(out.glob("matcher_final.part*.pt"))
    assert len(parts) >= 2 and all(p.stat().st_size < 16 * 2 ** 20 for p in parts)

    target = device_parts.join(out, "final", tmp_path / "joined", str(random_carhynet_dir))
    assert (tmp_path / "joined" / "car_hynet.pt").is_file()
    trained = load_gnn_matcher(target)
    assert trained.meta["device_run"]["step"] == 4
    # the start's threshold and the CAR-HyNet it trained on travel with the joined file (it
    # had the config's 0.2 and no CAR-HyNet to check the one beside it against)
    assert trained.config.match_threshold == 0.02
    assert trained.meta["carhynet_sha1"] == file_sha1(random_carhynet_dir / "car_hynet.pt")
    other = tmp_path / "other_carhynet"
    other.mkdir()
    torch.manual_seed(1)
    save_carhynet(CARHyNet(), other / "car_hynet.pt")
    assert device_run.main(["join", str(out), "--output", str(tmp_path / "mixed"),
                            "--carhynet_weights", str(other)]) == 2
    assert "trained on another CAR-HyNet" in one_line_error(capsys)
    assert not (tmp_path / "mixed").exists()
    before = dict(start.named_parameters())
    after = dict(trained.named_parameters())
    # the default groups: attention and dustbin train, SAGE / position encoder / final_proj stay
    # (parameters only: BatchNorm statistics follow the data in train mode everywhere)
    for name in before:
        if name.startswith(("sage.", "kenc.", "final_proj.")):
            assert torch.equal(before[name].half().float(), after[name].float()), name  # fp16 file
    assert not all(torch.equal(before[n].half().float(), after[n].float()) for n in before
                   if n.startswith("gnn."))

    # a part missing: a clear error, no weight file
    parts[-1].unlink()
    assert device_run.main(["join", str(out), "--output", str(tmp_path / "bad")]) == 2
    assert "incomplete" in capsys.readouterr().err
    assert not (tmp_path / "bad" / "gims_matcher.pt").exists()


def test_an_untrusted_init_names_the_flag_device_run_takes(tmp_path, capsys):
    """The safe loader's refusal names --trust_checkpoint, which device_run train now has."""
    import numpy as np
    from models.gnn_matcher import GNNMatcher, save_gnn_matcher
    init = tmp_path / "init.pt"
    save_gnn_matcher(GNNMatcher({"match_threshold": 0.05}), init)
    ckpt = torch.load(init, weights_only=True)
    ckpt["meta"]["lr"] = np.float64(1e-4)        # a NumPy value: refused by the safe loader
    torch.save(ckpt, init)
    from models.weights import UntrustedCheckpointError
    with pytest.raises(UntrustedCheckpointError, match="--trust_checkpoint"):
        device_steps.build_matcher(str(init), "cpu")
    model = device_steps.build_matcher(str(init), "cpu", trust_checkpoint=True)
    assert model.config.match_threshold == 0.05
    args = device_run.parse_args(["train", "--data", str(tmp_path), "--out", str(tmp_path / "o"),
                                  "--device", "cpu", "--trust_checkpoint"])
    assert args.trust_checkpoint


def test_bad_flags_are_one_line_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        device_run.parse_args(["train", "--data", str(tmp_path), "--out", str(tmp_path),
                               "--device", "cpu", "--pairs_per_step", "0"])
    assert exc.value.code == 2
    for weights in (["--neg_weight", "-1"], ["--pos_weight", "0", "--neg_weight", "0"]):
        with pytest.raises(SystemExit) as exc:
            device_run.parse_args(["train", "--data", str(tmp_path), "--out", str(tmp_path),
                                   "--device", "cpu", *weights])
        assert exc.value.code == 2
    assert device_run.main(["pack", "--data", str(tmp_path / "missing"),
                            "--out", str(tmp_path / "p")]) == 2
    assert device_run.main(["join", str(tmp_path), "--output", str(tmp_path / "j")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("error:") >= 3


class _Done:
    def __init__(self, value):
        self.value = value

    def ready(self):
        return True

    def wait(self, timeout=None):
        pass

    def get(self):
        if isinstance(self.value, Exception):
            raise self.value
        return self.value


class _Pool:
    """Runs the task at once; images listed in ``bad`` raise like a broken file would."""

    def __init__(self, bad):
        self.bad = bad

    def apply_async(self, fn, args):
        index, visit = args[0]
        return _Done(ValueError(f"image {index}") if index in self.bad else (index, visit))


def test_pair_pipeline_visits_every_image_with_new_warps_and_survives_bad_ones():
    pipe = device_pairs.PairPipeline(_Pool(bad=set()), count=5, depth=3, seed=0)
    got = []
    while len(got) < 10:
        got += pipe.ready(block=True)
    assert sorted(got[:5]) == [(i, 0) for i in range(5)]        # pass 0: each image once
    assert sorted(got[5:10]) == [(i, 1) for i in range(5)]      # pass 1: new warps
    pipe = device_pairs.PairPipeline(_Pool(bad={2}), count=5, depth=3, seed=0)
    got = []
    while len(got) < 8:
        got += pipe.ready(block=True)
    assert pipe.failed >= 1 and "image 2" in pipe.last_error and (2, 0) not in got
    broken = device_pairs.PairPipeline(_Pool(bad=set(range(5))), count=5, depth=3, seed=0)
    with pytest.raises(RuntimeError, match="pairs failed"):     # nothing works: stop
        for _ in range(10):
            broken.ready()


def test_probing_leaves_the_model_as_it_was(photos, random_carhynet_dir):
    from datasets.online_pairs import OnlineMatcherPairs
    from models.gnn_matcher import GNNMatcher
    pairs = list(OnlineMatcherPairs(sorted(photos.glob("*.png"))[:2], random_carhynet_dir,
                                    size=(160, 120), max_keypoints=64,
                                    graph_params=dict(beta=25.0, alpha=7.0, theta=8)))
    torch.manual_seed(0)
    model = GNNMatcher({"sage_backend": "torch"}).train()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    defaults = {"pos_weight": None, "neg_weight": None}
    first = device_steps.probe_loss(model, pairs, "cpu", defaults)
    assert first > 0 and device_steps.probe_loss(model, pairs, "cpu", defaults) == first
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_probe_loss_weighs_its_terms_as_training_does(photos, random_carhynet_dir):
    """--pos_weight / --neg_weight reach the loss: the total is linear in the two weights,
    and the defaults are models.losses' POS_WEIGHT and NEG_WEIGHT."""
    from datasets.online_pairs import OnlineMatcherPairs
    from models.gnn_matcher import GNNMatcher
    from models.losses import NEG_WEIGHT, POS_WEIGHT
    pairs = list(OnlineMatcherPairs(sorted(photos.glob("*.png"))[:2], random_carhynet_dir,
                                    size=(160, 120), max_keypoints=64,
                                    graph_params=dict(beta=25.0, alpha=7.0, theta=8)))
    torch.manual_seed(0)
    model = GNNMatcher({"sage_backend": "torch"}).train()

    def probe(pos, neg):
        return device_steps.probe_loss(model, pairs, "cpu", {"pos_weight": pos, "neg_weight": neg})

    pos, neg = probe(1.0, 0.0), probe(0.0, 1.0)
    assert pos > 0 and neg > 0
    assert probe(None, None) == pytest.approx(POS_WEIGHT * pos + NEG_WEIGHT * neg, rel=1e-5)
    assert probe(1.0, 0.45) == pytest.approx(pos + 0.45 * neg, rel=1e-5)


# --------------------------------------------------------------------------- bad input
# Each refusal is one line on stderr and exit status 2, before anything is written.

def one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_pack_refuses_an_output_it_must_not_replace(photos, tmp_path, capsys):
    def pack(data, out):
        return device_run.main(["pack", "--data", str(data), "--out", str(out),
                                "--heldout", "1", "--val", "1"])

    afile = tmp_path / "afile"
    afile.write_text("keep")
    for out in (afile, afile / "sub"):                 # a file, or a file as its parent
        assert pack(photos, out) == 2 and "is a file" in one_line_error(capsys)
    assert afile.read_text() == "keep" and not (tmp_path / "afile.partial").exists()
    other = tmp_path / "other"                          # a folder that is not an earlier pack
    other.mkdir()
    (other / "notes.txt").write_text("keep")
    assert pack(photos, other) == 2 and "not an earlier pack" in one_line_error(capsys)
    assert (other / "notes.txt").read_text() == "keep"
    source = tmp_path / "source"                        # the source folder itself
    shutil.copytree(photos, source)
    assert pack(source, source) == 2 and "source" in one_line_error(capsys)
    assert sorted(p.name for p in source.iterdir()) == sorted(p.name for p in photos.iterdir())
    packed = tmp_path / "packed"                        # an earlier pack as its own source
    assert pack(photos, packed) == 0
    capsys.readouterr()
    before = sorted(p.name for p in packed.iterdir())
    assert pack(packed, packed) == 2 and "source" in one_line_error(capsys)
    assert sorted(p.name for p in packed.iterdir()) == before
    listing = tmp_path / "list.txt"                     # a list of images that lie in --out
    listing.write_text("\n".join(str(packed / name) for name in before if name.endswith(".jpg")))
    assert pack(listing, packed) == 2 and "source image" in one_line_error(capsys)
    assert sorted(p.name for p in packed.iterdir()) == before


def test_pack_of_no_image_is_an_error_and_keeps_the_earlier_pack(photos, tmp_path, capsys):
    out = tmp_path / "packed"
    argv = ["pack", "--data", str(photos), "--out", str(out), "--heldout", "1", "--val", "1"]
    assert device_run.main([*argv, "--max_mib", "0.0001"]) == 2     # not even one image fits
    assert "nothing to pack" in one_line_error(capsys)
    assert not out.exists() and not (tmp_path / "packed.partial").exists()
    assert device_run.main(argv) == 0
    manifest = (out / "manifest.json").read_text()
    assert device_run.main([*argv, "--max_mib", "0.0001"]) == 2
    assert (out / "manifest.json").read_text() == manifest
    assert not (tmp_path / "packed.partial").exists()


def test_interrupted_pack_leaves_no_partial_folder(photos, tmp_path, monkeypatch, capsys):
    import cv2 as cv

    def interrupt(*args):
        raise KeyboardInterrupt
    monkeypatch.setattr(cv, "imencode", interrupt)
    out = tmp_path / "packed"
    try:
        rc = device_run.main(["pack", "--data", str(photos), "--out", str(out),
                              "--heldout", "1", "--val", "1"])
    except KeyboardInterrupt:             # escaping, it would stop the whole test session
        pytest.fail("Ctrl-C escaped main()")
    assert rc == 130
    assert capsys.readouterr().err == "interrupted\n"
    assert not out.exists() and not (tmp_path / "packed.partial").exists()


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    """A complete set of matcher_final parts, as a device run returns them."""
    from models.gnn_matcher import GNNMatcher
    folder = tmp_path_factory.mktemp("parts")
    names = device_parts.save_parts(GNNMatcher({"sage_backend": "torch"}), folder, "final",
                                  {"step": 3, "command": "test"})
    assert len(names) >= 2
    return folder


@pytest.mark.parametrize("bad", ["garbage", "truncated", "tensor", "empty dict", "wrong keys"])
def test_join_names_a_bad_part_and_writes_nothing(bad, parts, random_carhynet_dir, tmp_path,
                                                  capsys):
    folder = tmp_path / "parts"
    shutil.copytree(parts, folder)
    part = folder / "matcher_final.part1.pt"
    if bad == "garbage":
        part.write_bytes(b"not a torch file")
    elif bad == "truncated":
        part.write_bytes(part.read_bytes()[:100000])
    elif bad == "tensor":
        torch.save(torch.zeros(3), part)
    elif bad == "empty dict":
        torch.save({}, part)
    else:                        # a part whose tensors are not the matcher's
        saved = torch.load(part, weights_only=True)
        torch.save(dict(saved, model={"foo": torch.zeros(1), **dict(list(
            saved["model"].items())[1:])}), part)
    out = tmp_path / "joined"
    assert device_run.main(["join", str(folder), "--output", str(out),
                            "--carhynet_weights", str(random_carhynet_dir)]) == 2
    err = one_line_error(capsys)
    assert str(folder) in err and ("part1" in err or bad == "wrong keys"), err
    assert not out.exists()


def test_join_checks_its_output_and_the_carhynet_file_before_writing(parts, tmp_path, capsys):
    out = tmp_path / "joined"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert device_run.main(["join", str(parts), "--output", str(out),
                            "--carhynet_weights", str(empty)]) == 2
    assert "car_hynet.pt" in one_line_error(capsys) and not out.exists()
    afile = tmp_path / "afile"
    afile.write_text("keep")
    assert device_run.main(["join", str(parts), "--output", str(afile),
                            "--carhynet_weights", ""]) == 2
    assert "is a file" in one_line_error(capsys) and afile.read_text() == "keep"


def train_argv(data, out, *more):
    return ["train", "--data", str(data), "--out", str(out), "--device", "cpu",
            "--workers", "1", "--minutes", "0.5", "--probe_pairs", "1", "--init", "", *more]


def test_train_refuses_bad_input_before_the_log_and_the_pool(packed, random_carhynet_dir,
                                                             tmp_path, monkeypatch, capsys):
    import multiprocessing

    def no_pool(*args, **kwargs):
        raise AssertionError("the pair pool started")
    monkeypatch.setattr(multiprocessing, "get_context", no_pool)
    out = tmp_path / "out"
    out.mkdir()
    (out / "log.jsonl").write_text("an earlier run's log\n")
    empty = tmp_path / "empty"
    empty.mkdir()
    carhynet = ["--carhynet_weights", str(random_carhynet_dir)]
    for more, says in ((["--carhynet_weights", str(empty)], "car_hynet.pt"),
                       ([*carhynet, "--group_lr", "foo"], "--group_lr"),
                       ([*carhynet, "--init", str(tmp_path / "missing.pt")], "--init")):
        assert device_run.main(train_argv(packed, out, *more)) == 2
        assert says in one_line_error(capsys)
    assert device_run.main(train_argv(tmp_path / "nothing", tmp_path / "new", *carhynet)) == 2
    assert "not found" in one_line_error(capsys) and not (tmp_path / "new").exists()
    assert (out / "log.jsonl").read_text() == "an earlier run's log\n"
    afile = tmp_path / "afile"
    afile.write_text("keep")
    assert device_run.main(train_argv(packed, afile, *carhynet)) == 2
    assert "is a file" in one_line_error(capsys) and afile.read_text() == "keep"
    for flag in ("--device", "--pair_device"):           # refused by the parser: exit 2
        with pytest.raises(SystemExit) as exc:
            device_run.main(train_argv(packed, out, flag, "bogus"))
        assert exc.value.code == 2
        assert "not a device name" in one_line_error(capsys)


def test_a_pair_worker_that_cannot_start_fails_its_jobs(monkeypatch):
    """Raised in the initialiser, the error would make the pool restart the worker forever
    while the run waits for its first pair; kept, each job reports it."""
    import signal as signals

    from datasets import online_pairs
    from models.weights import WeightsNotFoundError

    def missing(*args):
        raise WeightsNotFoundError("weight file x/car_hynet.pt not found")
    monkeypatch.setattr(online_pairs, "make_front_end", missing)
    monkeypatch.setattr(signals, "signal", lambda *args: None)     # this is no worker
    monkeypatch.setattr(torch, "set_num_threads", lambda n: None)
    monkeypatch.setattr(device_pairs, "_WORKER", {})
    device_pairs.init_worker([], (160, 120), 64, "x", "cpu", "agc", {}, 0)
    with pytest.raises(RuntimeError, match="could not start: WeightsNotFoundError"):
        device_pairs.make_pair((0, 0))


class _Lost:
    """A job whose worker died: never ready."""

    def ready(self):
        return False

    def wait(self, timeout=None):
        assert timeout is not None and timeout < 1     # bounded by the deadline


class _DeadPool:
    def apply_async(self, fn, args):
        return _Lost()


def test_waiting_for_a_pair_ends_at_the_deadline():
    import time
    pipe = device_pairs.PairPipeline(_DeadPool(), count=3, depth=2, seed=0)
    with pytest.raises(device_pairs.PairError, match="deadline"):
        pipe.ready(block=True, deadline=time.perf_counter() + 0.05)


def test_join_refuses_parts_of_two_runs_and_never_writes_over_its_carhynet(
        parts, random_carhynet_dir, tmp_path, capsys):
    """Parts of two runs saved at the same step joined into one matcher; a --carhynet_weights
    folder that was also the --output had its gims_matcher.pt replaced before the copy failed."""
    from models.gnn_matcher import GNNMatcher
    other = tmp_path / "other"
    device_parts.save_parts(GNNMatcher({"sage_backend": "torch"}), other, "final",
                          {"step": 3, "command": "another run"})
    mixed = tmp_path / "mixed"
    shutil.copytree(parts, mixed)
    shutil.copy2(other / "matcher_final.part1.pt", mixed / "matcher_final.part1.pt")
    out = tmp_path / "joined"
    assert device_run.main(["join", str(mixed), "--output", str(out), "--carhynet_weights",
                            str(random_carhynet_dir)]) == 2
    assert "incomplete or from different saves" in one_line_error(capsys) and not out.exists()
    weights = tmp_path / "weights"
    shutil.copytree(random_carhynet_dir, weights)
    assert device_run.main(["join", str(parts), "--output", str(weights),
                            "--carhynet_weights", str(weights)]) == 0
    assert (weights / "gims_matcher.pt").is_file() and (weights / "car_hynet.pt").is_file()


def test_a_run_that_stopped_on_an_error_saves_its_steps_and_exits_2(
        packed, random_carhynet_dir, tmp_path, monkeypatch, capsys):
    def failing(*args, **kwargs):
        raise RuntimeError("CUDA error: an illegal memory access")
    monkeypatch.setattr(device_steps, "train_steps", failing)
    out = tmp_path / "out"
    rc = device_run.main(train_argv(packed, out, "--carhynet_weights", str(random_carhynet_dir),
                                    "--size", "160", "120", "--max_keypoints", "64"))
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: training stopped at step 0 (RuntimeError(") and \
        f"saved in {out}" in err
    assert list(out.glob("matcher_final.part*.pt"))

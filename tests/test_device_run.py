"""training/device_run.py: pack the training split, a CPU dry run of the device run, join."""
import json

import cv2
import pytest
import torch

from datasets.feature_cache import split_images
from datasets.images import list_images
from models.gnn_matcher import load_gnn_matcher
from training import device_run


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
    manifest = device_run.pack(str(photos), out, max_mib=50, seed=0, heldout=1, val=1,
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
    small = device_run.pack(str(photos), out, max_mib=0.02, seed=0, heldout=1, val=1,
                            split_seed=0, quality=90)
    assert small["packed"] < 6 and len(list(out.glob("*.jpg"))) == small["packed"]


def test_dry_run_on_cpu_trains_probes_and_joins(photos, random_carhynet_dir, tmp_path, capsys):
    from models.gnn_matcher import GNNMatcher, save_gnn_matcher
    from models.matcher_init import DEFAULT_SCALE, descriptor_preserving_init_
    start = GNNMatcher({})
    descriptor_preserving_init_(start, DEFAULT_SCALE)
    init = tmp_path / "init.pt"
    save_gnn_matcher(start, init)
    out = tmp_path / "out"
    rc = device_run.main(["train", "--data", str(photos), "--out", str(out), "--device", "cpu",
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

    target = device_run.join(out, "final", tmp_path / "joined", str(random_carhynet_dir))
    assert (tmp_path / "joined" / "car_hynet.pt").is_file()
    trained = load_gnn_matcher(target)
    assert trained.meta["device_run"]["step"] == 4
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

    def wait(self):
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
    pipe = device_run.PairPipeline(_Pool(bad=set()), count=5, depth=3, seed=0)
    got = []
    while len(got) < 10:
        got += pipe.ready(block=True)
    assert sorted(got[:5]) == [(i, 0) for i in range(5)]        # pass 0: each image once
    assert sorted(got[5:10]) == [(i, 1) for i in range(5)]      # pass 1: new warps
    pipe = device_run.PairPipeline(_Pool(bad={2}), count=5, depth=3, seed=0)
    got = []
    while len(got) < 8:
        got += pipe.ready(block=True)
    assert pipe.failed >= 1 and "image 2" in pipe.last_error and (2, 0) not in got
    broken = device_run.PairPipeline(_Pool(bad=set(range(5))), count=5, depth=3, seed=0)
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
    first = device_run.probe_loss(model, pairs, "cpu", defaults)
    assert first > 0 and device_run.probe_loss(model, pairs, "cpu", defaults) == first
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
        return device_run.probe_loss(model, pairs, "cpu", {"pos_weight": pos, "neg_weight": neg})

    pos, neg = probe(1.0, 0.0), probe(0.0, 1.0)
    assert pos > 0 and neg > 0
    assert probe(None, None) == pytest.approx(POS_WEIGHT * pos + NEG_WEIGHT * neg, rel=1e-5)
    assert probe(1.0, 0.45) == pytest.approx(pos + 0.45 * neg, rel=1e-5)

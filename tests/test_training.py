"""train.py: tiny end-to-end runs, resume, 2-process CPU DDP, and bad input."""
import json
import os
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

import train
from models.carhynet import CARHyNet
from models.hynet_loss import hynet_loss
from training import checkpoint
from training.distributed import (DeviceError, bf16_warning, launch, native_cpu_bf16,
                                  parse_devices)

TINY = ["--size", "160", "120", "--max_keypoints", "96", "--heldout", "1", "--val", "1",
        "--val_pairs", "1", "--cache_workers", "1", "--log_every", "1", "--save_every", "1"]
CARHYNET = ["--model", "carhynet", "--batch_size", "16", "--pairs_per_batch", "2"]
# BatchNorm buffers follow the data in train mode, also at --lr 0.
BATCHNORM_STATISTICS = ("running_mean", "running_var", "num_batches_tracked")


@pytest.fixture(scope="module")
def photo_folder(tmp_path_factory):
    """Seven textured photographs (crops of scikit-image samples), 200x150."""
    from skimage import data
    folder = tmp_path_factory.mktemp("photos")
    sources = [data.astronaut(), data.coffee(), data.chelsea()]
    k = 0
    for img in sources:
        bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        for y in (0, 150):
            if k < 7:
                cv2.imwrite(str(folder / f"img{k}.jpg"), cv2.resize(bgr[y:y + 300, :400], (200, 150)))
                k += 1
    cv2.imwrite(str(folder / f"img{k}.jpg"), cv2.resize(cv2.cvtColor(sources[0], cv2.COLOR_RGB2BGR), (200, 150)))
    return folder


def run(args, tmp_path, *extra):
    return train.main([*args, "--cache", str(tmp_path / "cache"), *extra])


def assert_refused(argv, message, capsys):
    """train.py's flag check refuses ``argv`` with exit status 2 and ``message`` on stderr."""
    with pytest.raises(SystemExit) as exit_:
        train.parse_args(argv)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


def test_hynet_loss_decreases_when_overfitting_one_batch():
    torch.manual_seed(0)
    net = CARHyNet()
    a = torch.rand(16, 3, 32, 32)
    p = (a + 0.05 * torch.randn_like(a)).clamp(0, 1)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses = []
    for _ in range(8):
        loss, _ = hynet_loss(net(a, raw=True), net(p, raw=True))
        assert torch.isfinite(loss)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert losses[-1] < losses[0]


def _hynet_code_triplets(a, p, margin, alpha, dist_th=8e-3):
    """HyNet's triplet terms written out as its code computes them: L2 distances, the
    hardest of four negatives by distance with those <= dist_th passed over, then
    max(0, m + (d_p + alpha d_p^2 / 2) - (d_n + alpha d_n^2 / 2))."""
    a = (a / a.norm(dim=1, keepdim=True)).double()
    p = (p / p.norm(dim=1, keepdim=True)).double()
    dist = lambda x, y: torch.cdist(x, y)                     # noqa: E731
    eye = torch.eye(len(a), dtype=torch.bool)
    far = lambda d: d.masked_fill(eye | (d <= dist_th), 9.0)   # noqa: E731
    lr, ll, rr = dist(a, p), dist(a, a), dist(p, p)
    d_neg = torch.stack([far(lr).min(1).values, far(lr).min(0).values,
                         far(ll).min(1).values, far(rr).min(1).values]).min(0).values
    d_pos = lr.diagonal()
    return (margin + (d_pos + alpha * d_pos ** 2 / 2)
            - (d_neg + alpha * d_neg ** 2 / 2)).clamp_min(0)


def test_the_reference_hynet_loss_is_hynets_code():
    """The default form is HyNet's triplet term (no division by alpha + 2, false negatives
    closer than 8e-3 passed over); 'normalised' is it divided by 4 at four times the margin."""
    torch.manual_seed(0)
    raw_a = torch.randn(12, 128)
    raw_p = raw_a + 0.8 * torch.randn(12, 128)
    raw_p[5] = raw_a[3] * 2.0           # a false negative: row 3's anchor seen again as row 5's partner
    _, scalars = hynet_loss(raw_a, raw_p, margin=1.2, norm_weight=0.0)
    want = _hynet_code_triplets(raw_a, raw_p, 1.2, 2.0)
    assert scalars["triplet"] == pytest.approx(float(want.mean()), rel=1e-5)
    assert 0 < scalars["active"] < 1
    # without the false-negative rule, at 4x the margin, scaled by 1/4: the normalised form
    _, normalised = hynet_loss(raw_a, raw_p, margin=1.2, norm_weight=0.0, form="normalised")
    plain = _hynet_code_triplets(raw_a, raw_p, 4.8, 2.0, dist_th=-1.0)
    assert normalised["triplet"] == pytest.approx(float(plain.mean()) / 4, rel=1e-5)
    assert normalised["triplet"] != pytest.approx(scalars["triplet"], rel=1e-2)
    with pytest.raises(ValueError, match="unknown HyNet loss form"):
        hynet_loss(raw_a, raw_p, form="paper")


def test_a_run_recorded_before_hynet_form_resumes_in_the_form_it_used():
    """The CAR-HyNet runs before session 47 predate --hynet_form and used the normalised form:
    their records read so, a resume keeps it and refuses a change of form."""
    from training.loop import check_same_objective
    old = {"model": "carhynet", "margin": 1.2}
    assert checkpoint.with_flag_history(old)["hynet_form"] == "normalised"
    assert "hynet_form" not in checkpoint.with_flag_history({"model": "gims"})
    args = train.parse_args(["--model", "carhynet", "--output", "x", "--data", "d"])
    assert args.hynet_form == "reference"
    with pytest.raises(ValueError, match="--hynet_form normalised -> reference"):
        check_same_objective(args, checkpoint.with_flag_history(old))


def test_hynet_form_is_a_carhynet_flag(capsys):
    assert_refused(["--model", "gims", "--hynet_form", "normalised", "--data", "d"],
                   "--margin and --hynet_form apply to --model carhynet only", capsys)


def test_carhynet_then_gims_train_on_a_tiny_folder_and_resume(photo_folder, tmp_path, capsys):
    out, weights = tmp_path / "run_c", tmp_path / "weights"
    assert run([*CARHYNET, "--pairs", "cache", "--data", str(photo_folder), "--output", str(out),
                "--max_steps", "2", "--val_every", "2", "--export", str(weights), *TINY],
               tmp_path) == 0
    assert (weights / "car_hynet.pt").is_file()
    steps = [json.loads(line).get("step") for line in open(out / "log.jsonl")]
    assert 2 in steps
    # --resume continues the step count from last.pt
    assert run([*CARHYNET, "--pairs", "cache", "--data", str(photo_folder), "--output", str(out),
                "--max_steps", "3", "--val_every", "10", "--resume", *TINY], tmp_path) == 0
    ckpt = checkpoint.load(out / "last.pt", "carhynet")
    assert ckpt["step"] == 3
    # the matcher trains on fixed cached pairs (--use_cache) with the exported CAR-HyNet
    out_g = tmp_path / "run_g"
    train_cache = next((tmp_path / "cache" / "train").iterdir())
    val_cache = next((tmp_path / "cache" / "val").iterdir())
    assert run(["--model", "gims", "--data", str(photo_folder), "--output", str(out_g),
                "--max_steps", "2", "--val_every", "2", "--carhynet_weights", str(weights),
                "--use_cache", str(train_cache), str(val_cache),
                "--export", str(weights), *TINY], tmp_path) == 0
    assert (weights / "gims_matcher.pt").is_file()
    val = [json.loads(line) for line in open(out_g / "log.jsonl") if "validation" in line]
    assert [v["step"] for v in val] == [0, 2]          # the start is validated too
    assert cv2.imread(str(out_g / "curves.png")) is not None    # redrawn at each validation
    assert {"auc5", "auc10", "correct", "match_threshold", "by_threshold"} <= set(val[-1]["validation"])
    per_pair = val[-1]["validation"]["per_pair"]          # paired comparisons between steps
    assert len(per_pair["names"]) == 1 and per_pair["names"][0].startswith("0/")  # seed/image
    assert len(per_pair["t0.02"]["corner_error"]) == len(per_pair["t0.2"]["correct"]) == 1
    exported = torch.load(weights / "gims_matcher.pt", weights_only=True)
    assert exported["meta"]["carhynet_sha1"] and "run_args" in exported["meta"]
    # last.pt holds no validation: its export says which threshold it keeps
    capsys.readouterr()
    assert run(["--model", "gims", "--output", str(out_g), "--export", str(tmp_path / "w_last"),
                "--export_only", "--export_checkpoint", "last.pt"], tmp_path) == 0
    assert "holds no validation" in capsys.readouterr().out
    # --init fine-tunes from a shipped weight file: step 0 starts from those weights
    out_i = tmp_path / "run_init"
    assert run(["--model", "gims", "--data", str(photo_folder), "--output", str(out_i),
                "--max_steps", "1", "--val_every", "5", "--carhynet_weights", str(weights),
                "--pair_workers", "0",
                "--init", str(weights / "gims_matcher.pt"), "--lr", "0", *TINY], tmp_path) == 0
    shipped = torch.load(weights / "gims_matcher.pt", weights_only=True)["model"]
    tuned = checkpoint.load(out_i / "last.pt", "gims")["model"]
    assert set(tuned) == set(shipped)
    for k, v in shipped.items():     # lr 0: no parameter moved (biases and bin_score too)
        if not k.endswith(BATCHNORM_STATISTICS):   # which train mode updates from the data
            torch.testing.assert_close(tuned[k], v.float() if v.is_floating_point() else v)
    # a new car_hynet.pt written beside the matcher fitted to the old one is said at once
    capsys.readouterr()
    # (--export_only takes the run's --model, as --resume does)
    assert run(["--output", str(out), "--export", str(weights), "--export_only",
                "--export_checkpoint", "last.pt"], tmp_path) == 0
    assert f"note: {weights / 'gims_matcher.pt'} was trained on another CAR-HyNet" in \
        capsys.readouterr().out


def test_rng_state_round_trips_through_a_safe_load(tmp_path):
    """The three generators come back from a checkpoint read with weights_only=True."""
    import random
    from training.checkpoint import rng_state, set_rng_state

    def draw():
        return torch.rand(3).tolist(), np.random.rand(3).tolist(), random.random()

    torch.manual_seed(1), np.random.seed(2), random.seed(3)
    draw()
    torch.save({"rng": rng_state()}, tmp_path / "c.pt")
    first = draw()
    draw()
    set_rng_state(torch.load(tmp_path / "c.pt", weights_only=True)["rng"])
    assert draw() == first


def test_resumed_carhynet_run_equals_an_uninterrupted_one(photo_folder, tmp_path):
    """CAR-HyNet draws from the global generator (dropout): a resume equals the whole run
    only when last.pt gives the generators back."""
    common = [*CARHYNET, "--pairs", "cache", "--data", str(photo_folder), "--val_every", "100",
              *TINY]
    assert run([*common, "--output", str(tmp_path / "whole"), "--max_steps", "3"], tmp_path) == 0
    assert run([*common, "--output", str(tmp_path / "cut"), "--max_steps", "2"], tmp_path) == 0
    assert run(["--output", str(tmp_path / "cut"), "--max_steps", "3", "--resume"],
               tmp_path) == 0
    whole = checkpoint.load(tmp_path / "whole" / "last.pt", "carhynet")["model"]
    cut = checkpoint.load(tmp_path / "cut" / "last.pt", "carhynet")["model"]
    assert set(whole) == set(cut)
    for k, v in whole.items():
        assert torch.equal(v, cut[k]), k


def _train_and_save(rank, world, device, args):
    from training.loop import train as train_loop
    from training.tasks import TASKS
    task = TASKS[args.model](args, args.train_dir, args.val_dir)
    model, _ = train_loop(rank, world, device, args, task)
    torch.save(model.state_dict(), f"{args.output}/replica{rank}.pt")


@pytest.mark.parametrize("accumulate", ["1", "2"])
def test_two_process_cpu_ddp_keeps_replicas_identical(photo_folder, tmp_path, accumulate):
    # With --accumulate 2 the first batch of each step is backpropagated under no_sync().
    args = train.parse_args([*CARHYNET, "--pairs", "cache", "--data", str(photo_folder),
                             "--output", str(tmp_path), "--max_steps", "2", "--val_every", "10",
                             "--procs", "2", "--accumulate", accumulate,
                             "--pairs_per_batch", "1",         # 3 batches per process
                             "--cache", str(tmp_path / "cache"), *TINY])
    args.train_dir, args.val_dir = train.prepare_data(args)
    launch(_train_and_save, parse_devices(None, 2), args)
    r0 = torch.load(tmp_path / "replica0.pt")
    r1 = torch.load(tmp_path / "replica1.pt")
    init = CARHyNet().state_dict()
    params = {name for name, _ in CARHyNet().named_parameters()}
    changed = False
    # Parameters must agree exactly; BatchNorm running statistics are per process between
    # DDP's buffer broadcasts, and only rank 0's are ever saved.
    for k in params:
        torch.testing.assert_close(r0[k], r1[k], rtol=0, atol=0)
        changed |= not torch.equal(r0[k], init[k]) and r0[k].is_floating_point()
    assert changed


def test_bad_inputs_are_clear_errors(tmp_path, capsys, photo_folder):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert run([*CARHYNET, "--data", str(empty), *TINY], tmp_path) == 2
    assert run([*CARHYNET, "--data", str(tmp_path / "missing"), *TINY], tmp_path) == 2
    out = tmp_path / "corrupt"
    out.mkdir()
    (out / "last.pt").write_bytes(b"not a checkpoint")
    assert run([*CARHYNET, "--data", str(photo_folder), "--output", str(out), "--resume", *TINY],
               tmp_path) == 2
    assert run([*CARHYNET, "--data", str(photo_folder), "--gpus", "7", *TINY], tmp_path) == 2
    err = capsys.readouterr().err
    assert err.count("error:") == 4 and "Traceback" not in err
    assert "unreadable" in err and "GPU" in err
    with pytest.raises(DeviceError):
        parse_devices("0,0", 1)
    with pytest.raises(DeviceError, match="--gpus is empty"):     # it trained on the CPU
        parse_devices(" ", 1)


AVX2_CPU = "processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu sse avx2 fma\n"
AMX_CPU = "model name\t: Xeon\nflags\t\t: avx2 avx512f avx512_bf16 amx_bf16 amx_tile\n"


def test_bf16_on_a_cpu_without_native_bf16_warns():
    assert native_cpu_bf16(AVX2_CPU) is False and native_cpu_bf16(AMX_CPU) is True
    assert native_cpu_bf16("no flags here") is None
    warning = bf16_warning(["cpu"], True, AVX2_CPU)
    assert warning.startswith("warning: --bf16") and "AMD EPYC" in warning
    assert bf16_warning(["cpu"], True, AMX_CPU) is None
    assert bf16_warning(["cpu"], False, AVX2_CPU) is None
    assert bf16_warning(["cuda:0"], True, AVX2_CPU) is None   # GPUs have bf16 units
    assert bf16_warning(["cpu"], True, "") is None            # unknown CPU: no guess


def test_unreadable_images_are_skipped_with_a_count(photo_folder, tmp_path, capsys):
    folder = tmp_path / "mixed"
    folder.mkdir()
    for p in sorted(photo_folder.glob("*.jpg")):
        (folder / p.name).write_bytes(p.read_bytes())
    (folder / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    args = train.parse_args([*CARHYNET, "--data", str(folder), "--cache", str(tmp_path / "c"), *TINY])
    train.prepare_data(args)
    assert "skipped 1 unreadable" in capsys.readouterr().out


# --- CAR-HyNet's fresh patch pairs --------------------------------------------------------------
def _patch_pairs(photo_folder, **kw):
    from datasets.online_patches import OnlinePatchPairs
    paths = sorted(photo_folder.glob("*.jpg"))
    return OnlinePatchPairs(paths, size=(160, 120), max_keypoints=96, images_per_batch=2,
                            pairs_per_image=8, **kw)


def test_positive_patches_are_true_correspondences(photo_bgr):
    from datasets.online_patches import positive_patches
    rng = np.random.default_rng(0)
    # The same view twice: every keypoint is its own partner, so the patches are equal.
    a, p = positive_patches(photo_bgr, photo_bgr.copy(), np.eye(3), 200, 30, rng)
    assert a.dtype == np.uint8 and a.shape == (30, 3, 32, 32)
    np.testing.assert_array_equal(a, p)
    # A shift by (7, 5) px: partners differ from a random other patch far more than they differ
    # from each other (same scene content, re-detected and re-cut in the shifted view).
    shifted = np.roll(photo_bgr, (5, 7), axis=(0, 1))
    H = np.array([[1, 0, 7], [0, 1, 5], [0, 0, 1]], float)
    a, p = positive_patches(photo_bgr, shifted, H, 300, 40, rng)
    assert len(a) >= 20
    partner = np.abs(a.astype(int) - p).mean()
    other = np.abs(a.astype(int) - np.roll(p, 1, axis=0)).mean()
    assert partner < 0.5 * other
    blank = np.zeros_like(photo_bgr)
    a, p = positive_patches(blank, blank, np.eye(3), 200, 30, rng)   # no keypoints at all
    assert a.shape == p.shape == (0, 3, 32, 32)


def test_positive_patches_radius_keeps_only_precise_partners(photo_bgr):
    from datasets.online_patches import positive_patches
    # The view is shifted by (7, 5) px, but the homography says (7, 3): every re-detected
    # partner lies 2 px from its projection, inside the 3 px default and outside 1 px (only
    # a keypoint that happens to lie near another's projection can still pair up).
    shifted = np.roll(photo_bgr, (5, 7), axis=(0, 1))
    H = np.array([[1, 0, 7], [0, 1, 3], [0, 0, 1]], float)
    loose, _ = positive_patches(photo_bgr, shifted, H, 300, 300, np.random.default_rng(0))
    tight, _ = positive_patches(photo_bgr, shifted, H, 300, 300, np.random.default_rng(0),
                                positive_px=1.0)
    assert len(loose) >= 40
    assert len(tight) < 0.1 * len(loose)


def test_shifted_patches_are_cut_off_the_true_projection(photo_bgr):
    from datasets.online_patches import positive_patches, shifted_keypoints
    from features.sift import detect_sift
    kp = detect_sift(photo_bgr, 200)
    pairs = np.stack([np.arange(len(kp)), np.arange(len(kp))], 1)
    H = np.array([[1, 0, 7], [0, 1, 5], [0, 0, 1]], float)
    moved = shifted_keypoints(kp, kp, pairs, H, (2.0, 5.0), np.random.default_rng(0))
    off = np.linalg.norm(moved.xy - (kp.xy + [7, 5]), axis=1)
    assert off.min() >= 2.0 - 1e-4 and off.max() <= 5.0 + 1e-4
    np.testing.assert_array_equal(moved.size, kp.size)            # the partner's scale and
    np.testing.assert_array_equal(moved.angle, kp.angle)          # orientation are kept
    # The same view twice: partners equal their anchors, the shifted patches do not.
    a, p, s = positive_patches(photo_bgr, photo_bgr.copy(), np.eye(3), 200, 30,
                               np.random.default_rng(0), shift_px=(2.0, 5.0))
    assert a.shape == p.shape == s.shape == (30, 3, 32, 32)
    np.testing.assert_array_equal(a, p)
    assert np.abs(a.astype(int) - s).mean() > 1.0
    blank = np.zeros_like(photo_bgr)
    parts = positive_patches(blank, blank, np.eye(3), 200, 30, np.random.default_rng(0),
                             shift_px=(2.0, 5.0))
    assert len(parts) == 3 and all(x.shape == (0, 3, 32, 32) for x in parts)


def test_shift_loss_asks_the_partner_to_beat_its_shifted_patch():
    import torch
    from models.hynet_loss import shift_loss
    a = torch.nn.functional.normalize(torch.randn(8, 128), dim=1)
    far = torch.nn.functional.normalize(torch.randn(8, 128), dim=1)
    loss, s = shift_loss(a, a.clone(), far)            # partner exact, shifted unrelated
    assert float(loss) == 0.0 and s["shift_violations"] == 0.0
    loss, s = shift_loss(a, far, a.clone())            # the shifted patch is the closer one
    assert float(loss) > 0.1 and s["shift_violations"] == 1.0
    raw_s = (0.8 * a + 0.2 * far.roll(1, 0)).requires_grad_(True)
    shift_loss(a, 0.9 * a + 0.1 * far, raw_s)[0].backward()
    # a step down the loss moves the shifted descriptor away from the anchor
    cos = lambda x: torch.nn.functional.cosine_similarity(a, x).mean()  # noqa: E731
    assert float(cos(raw_s.detach() - 0.1 * raw_s.grad)) < float(cos(raw_s.detach()))


def test_online_patch_batches_are_fresh_every_epoch_and_resume_exactly(photo_folder):
    from datasets.online_pairs import online_loader
    full = list(_patch_pairs(photo_folder, epoch=0))
    count = len(list(photo_folder.glob("*.jpg")))
    assert len(full) == count // 2 and len(full) >= 3
    for a, p in full:
        assert a.shape == p.shape and a.dtype == torch.uint8 and 0 < len(a) <= 16
    later = list(online_loader(_patch_pairs(photo_folder, epoch=0, start=1), 1))
    assert len(later) == len(full) - 1
    for (a, p), (a2, p2) in zip(full[1:], later):     # through a worker, from batch 1 on
        assert torch.equal(a, a2) and torch.equal(p, p2)
    again = list(_patch_pairs(photo_folder, epoch=1))
    assert not any(len(a) == len(b) and torch.equal(a, b) for (a, _), (b, _) in zip(full, again))


def test_carhynet_trains_on_online_pairs_and_validates_beside_sift(photo_folder, tmp_path):
    out = tmp_path / "run_online"
    assert run([*CARHYNET, "--data", str(photo_folder), "--output", str(out), "--max_steps", "2",
                "--val_every", "2", "--export", str(tmp_path / "w"), *TINY], tmp_path) == 0
    assert not (tmp_path / "cache" / "train").exists()     # online: no training cache
    meta = torch.load(tmp_path / "w" / "car_hynet.pt", weights_only=True)["meta"]
    assert {"top1_accuracy", "sift_top1"} <= set(meta["validation"])    # travels with the file
    val = [json.loads(line)["validation"] for line in open(out / "log.jsonl")
           if "validation" in line]
    assert len(val) == 2                                    # step 0 and step 2
    for v in val:
        assert 0 <= v["top1_accuracy"] <= 1 and 0 < v["sift_top1"] <= 1 and v["val_positives"] > 0
    assert checkpoint.load(out / "last.pt", "carhynet")["step"] == 2
    # --export_checkpoint writes another checkpoint of the run than best.pt
    last = tmp_path / "w_last"
    assert run(["--model", "carhynet", "--output", str(out), "--export", str(last),
                "--export_only", "--export_checkpoint", "last.pt"], tmp_path) == 0
    assert torch.load(last / "car_hynet.pt", weights_only=True)["meta"]["step"] == 2
    assert run(["--model", "carhynet", "--output", str(out), "--export", str(last),
                "--export_only", "--export_checkpoint", "step9.pt"], tmp_path) != 0


def test_carhynet_trains_with_shifted_negatives(photo_folder, tmp_path):
    out = tmp_path / "run_shift"
    assert run([*CARHYNET, "--data", str(photo_folder), "--output", str(out), "--max_steps", "1",
                "--val_every", "1", "--positive_px", "1", "--shift_negatives", "2", "5",
                *TINY], tmp_path) == 0
    steps = [json.loads(line) for line in open(out / "log.jsonl") if '"shift"' in line]
    assert steps and {"shift", "shift_sim", "shift_violations"} <= set(steps[0])


def test_carhynet_trains_with_the_matching_term(photo_folder, tmp_path):
    out = tmp_path / "run_match"
    assert run([*CARHYNET, "--data", str(photo_folder), "--output", str(out), "--max_steps", "1",
                "--val_every", "1", "--match_weight", "1", *TINY], tmp_path) == 0
    steps = [json.loads(line) for line in open(out / "log.jsonl") if '"match"' in line]
    assert steps and {"match", "match_pos", "match_neg", "triplet"} <= set(steps[0])


def test_pair_patches_hold_every_keypoint_and_its_partner(photo_bgr):
    from datasets.online_patches import pair_patches
    p0, p1, gt0, gt1 = pair_patches(photo_bgr, photo_bgr.copy(), np.eye(3), 150)
    assert p0.dtype == np.uint8 and p0.shape == p1.shape == (150, 3, 32, 32)
    # The same view: a keypoint's partner is itself, or (where SIFT put several orientations
    # on one spot, which are no mutual nearest neighbours) none; the patches then agree.
    rows = np.flatnonzero(gt0 >= 0)
    assert len(rows) > 0.6 * 150 and (gt0[rows] == rows).all() and (gt1[rows] == rows).all()
    np.testing.assert_array_equal(p0[rows], p1[gt0[rows]])
    blank = np.zeros_like(photo_bgr)
    p0, p1, gt0, gt1 = pair_patches(photo_bgr, blank, np.eye(3), 150)
    assert len(p0) == 150 and len(p1) == 0 and (gt0 == -1).all() and len(gt1) == 0


def test_whole_pair_batches_index_partners_within_their_pair(photo_folder):
    dataset = _patch_pairs(photo_folder, whole_pairs=True)
    p0, p1, gt0, gt1, counts = next(iter(dataset))
    assert counts.shape == (2, 2) and counts.sum(0).tolist() == [len(p0), len(p1)]
    assert len(gt0) == len(p0) and len(gt1) == len(p1)
    first = counts[0].tolist()
    for labels, own, other in ((gt0, first[0], first[1]), (gt1, first[1], first[0])):
        assert labels[:own].max() < other and labels.min() >= -1
    # partners agree both ways inside the first pair
    g0, g1 = gt0[:first[0]], gt1[:first[1]]
    rows = (g0 >= 0).nonzero().squeeze(1)
    assert len(rows) > 0 and (g1[g0[rows]] == rows).all()


def test_matching_loss_is_the_untrained_matchers_assignment_nll():
    """The descriptor's matching term is the NLL (both terms weighted 1) of the very
    assignment that the matcher's descriptor-preserving start computes in eval mode."""
    from models.gnn_matcher import GNNMatcher
    from models.hynet_loss import matching_loss
    from models.losses import assignment_nll
    from models.matcher_init import (BIN_SCORE, DEFAULT_SCALE, descriptor_preserving_init_,
                                     init_score_factor)
    from test_gnn_matcher import synthetic_pair
    from training.tasks import MATCH_SINKHORN_ITERATIONS
    torch.manual_seed(0)
    model = descriptor_preserving_init_(GNNMatcher({"sage_backend": "torch"})).eval()
    data, gt0, gt1 = synthetic_pair(60, 40, seed=1)
    with torch.no_grad():
        z = model(data)["log_assignment"]
    assert model.sinkhorn_steps() == MATCH_SINKHORN_ITERATIONS
    expected = assignment_nll(z, gt0, gt1, pos_weight=1.0, neg_weight=1.0)["total"]
    raw0, raw1 = 3.0 * data["descriptors0"], 0.5 * data["descriptors1"]   # norms do not count
    factor = init_score_factor(model.config, DEFAULT_SCALE)
    loss, scalars = matching_loss(raw0, raw1, gt0, gt1, factor, BIN_SCORE,
                                  MATCH_SINKHORN_ITERATIONS)
    torch.testing.assert_close(loss, expected, rtol=0, atol=2e-4)
    assert {"match_pos", "match_neg"} <= set(scalars)
    wrong = torch.roll(gt0, 1)
    wrong[gt0 < 0] = -1
    worse, _ = matching_loss(raw0, raw1, wrong, _inverse(wrong, len(gt1)), factor,
                             BIN_SCORE, MATCH_SINKHORN_ITERATIONS)
    assert worse > loss + 1.0


def _inverse(gt0: torch.Tensor, m: int) -> torch.Tensor:
    gt1 = torch.full((m,), -1, dtype=torch.int64)
    rows = (gt0 >= 0).nonzero().squeeze(1)
    gt1[gt0[rows]] = rows
    return gt1


def test_whole_pair_loss_pairs_hynet_positives_across_the_batch(photo_folder, tmp_path):
    """Image 1 of each pair is image 0 again (in another keypoint order): the positives that
    the loss gathers from the whole batch must be identical patches (similarity 1)."""
    args = train.parse_args([*CARHYNET, "--data", str(photo_folder), "--match_weight", "1",
                             "--output", str(tmp_path / "r")])
    from training.tasks import CARHyNetTask
    task = CARHyNetTask(args)
    gen = torch.Generator().manual_seed(0)
    patches, gt0, gt1, counts = [], [], [], []
    for n in (7, 5):
        p0 = torch.randint(0, 256, (n, 3, 32, 32), dtype=torch.uint8, generator=gen)
        order = torch.randperm(n, generator=gen)
        patches.append((p0, p0[order]))
        inverse = torch.argsort(order)
        gt0.append(inverse)
        gt1.append(order)
        counts.append((n, n))
    batch = (torch.cat([p[0] for p in patches]), torch.cat([p[1] for p in patches]),
             torch.cat(gt0), torch.cat(gt1), torch.tensor(counts))
    model = task.build_model().eval()
    loss, scalars = task.loss(model, batch, "cpu")
    assert torch.isfinite(loss) and scalars["pos_sim"] > 0.999
    assert {"match", "match_pos", "match_neg", "triplet"} <= set(scalars)


@pytest.mark.parametrize("flags, message", [
    (["--shift_negatives", "5", "2"], "0 < LOW <= HIGH"),
    (["--shift_negatives", "2", "5"], "must exceed --positive_px"),        # 3 px partners
    (["--shift_negatives", "4", "6", "--pairs", "cache"], "online only"),
    (["--shift_margin", "0.2"], "need --shift_negatives"),
    (["--match_weight", "1", "--pairs", "cache"], "online only"),
    (["--match_weight", "1", "--shift_negatives", "2", "5", "--positive_px", "1"],
     "cannot be combined"),
    (["--match_weight", "-1"], "--match_weight"),
])
def test_shifted_negative_flags_are_checked(photo_folder, flags, message, capsys):
    assert_refused([*CARHYNET, "--data", str(photo_folder), *flags], message, capsys)


# --- the matcher's fresh pairs, resume and best-checkpoint guarantees ---------------------------
GIMS = ["--model", "gims", "--pair_workers", "0", "--warmup", "2"]


def _online(photo_folder, random_carhynet_dir, **kw):
    from datasets.online_pairs import OnlineMatcherPairs
    paths = sorted(photo_folder.glob("*.jpg"))
    return OnlineMatcherPairs(paths, random_carhynet_dir, size=(160, 120), max_keypoints=64,
                              graph_params=dict(beta=25.0, alpha=7.0, theta=8), **kw)


def test_online_pairs_are_fresh_every_epoch_and_the_same_through_a_worker(photo_folder,
                                                                          random_carhynet_dir):
    from datasets.online_pairs import online_loader
    inline = list(_online(photo_folder, random_carhynet_dir, epoch=0))
    count = len(list(photo_folder.glob("*.jpg")))
    assert len(inline) == count and sorted(p["index"] for p in inline) == list(range(count))
    worker = list(online_loader(_online(photo_folder, random_carhynet_dir, epoch=0, start=5), 1))
    assert [p["index"] for p in worker] == [p["index"] for p in inline[5:]]
    for a, b in zip(worker, inline[5:]):
        for key in ("kpts0", "desc1", "gt0", "H"):
            np.testing.assert_array_equal(a[key], b[key])
        np.testing.assert_array_equal(a["graph1"].edges, b["graph1"].edges)
    again = {p["index"]: p for p in _online(photo_folder, random_carhynet_dir, epoch=1)}
    for p in inline:
        assert not np.allclose(again[p["index"]]["H"], p["H"])    # a new homography per visit
    pair = inline[0]
    assert pair["desc0"].shape == (len(pair["kpts0"]), 128)
    assert pair["gt0"].shape == (pair["graph0"].num_kept,)
    # The SIFT sizes travel with the keypoints, to the matcher's kept vertices.
    from training.tasks import matcher_inputs
    assert pair["ksize0"].shape == (len(pair["kpts0"]),) and (pair["ksize0"] > 0).all()
    data = matcher_inputs(pair, "cpu")
    np.testing.assert_array_equal(data["sizes1"].numpy(), pair["ksize1"][pair["graph1"].kept])


def test_matcher_labels_follow_positive_px(photo_folder):
    from datasets.online_pairs import build_training_pair
    # Image 1 is image 0 shifted by (5, 0); the odd keypoints' partners lie 2 px off their
    # projection: matches at the 3 px default, dustbin at 1 px.
    rng = np.random.default_rng(0)
    # x 3 px apart, so that every keypoint's nearest projection is its own partner's.
    kpts0 = np.stack([20 + 3 * np.arange(40), rng.uniform(20, 100, 40)], 1).astype(np.float32)
    kpts1 = kpts0 + [5, 0]
    kpts1[1::2, 1] += 2.0
    desc = rng.normal(size=(40, 128)).astype(np.float32)
    record = {"kpts0": kpts0, "kpts1": kpts1, "desc0": desc, "desc1": desc,
              "H": np.array([[1, 0, 5], [0, 1, 0], [0, 0, 1]], float), "size": (160, 120)}
    loose = build_training_pair(record, 64, "delaunay", {})
    tight = build_training_pair(record, 64, "delaunay", {}, positive_px=1.0)
    np.testing.assert_array_equal(loose["gt0"], np.arange(40))
    np.testing.assert_array_equal(tight["gt0"][::2], np.arange(0, 40, 2))
    assert (tight["gt0"][1::2] == -1).all() and (tight["gt1"][1::2] == -1).all()
    args = train.parse_args([*GIMS, "--data", str(photo_folder), "--positive_px", "1"])
    assert args.positive_px == 1.0
    # The imprecise partners: the odd keypoints' (2 px off), listed only beyond the labels.
    near = build_training_pair(record, 64, "delaunay", {}, positive_px=1.0, near_px=3.0)
    np.testing.assert_array_equal(near["gt0"], tight["gt0"])
    np.testing.assert_array_equal(near["near0"][1::2], np.arange(1, 40, 2))
    assert (near["near0"][::2] == -1).all()
    assert "near0" not in tight


def test_a_run_with_the_near_miss_term(photo_folder, random_carhynet_dir, tmp_path, capsys):
    """--near_miss_weight trains (its term is logged) and its flags are checked."""
    common = [*GIMS, "--data", str(photo_folder), "--carhynet_weights", str(random_carhynet_dir),
              "--val_every", "100", *TINY, "--max_steps", "2", "--warmup", "0"]
    out = tmp_path / "near"
    assert run([*common, "--output", str(out), "--positive_px", "1",
                "--near_miss_weight", "1"], tmp_path) == 0
    logged = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert any("near_miss" in json.dumps(r) for r in logged)
    assert run([*common, "--output", str(tmp_path / "bin"), "--positive_px", "1",
                "--near_miss_weight", "1", "--near_miss_target", "dustbin"], tmp_path) == 0
    for flags, message in ((["--near_miss_weight", "1"], "must exceed --positive_px"),
                           (["--near_miss_target", "dustbin"], "needs --near_miss_weight"),
                           (["--near_miss_weight", "-1"], "must be >= 0"),
                           (["--model", "carhynet", "--near_miss_weight", "1",
                             "--near_miss_px", "4"], "--model gims only")):
        assert_refused([*GIMS, "--data", str(photo_folder), *flags], message, capsys)


def test_the_loss_weights_reach_the_loss_and_are_checked(photo_folder, random_carhynet_dir,
                                                         tmp_path, capsys):
    """--pos_weight / --neg_weight weight the NLL's two terms of every logged step (one term
    alone: the step's loss is that term), default to the reference's values, and are checked."""
    from models.losses import NEG_WEIGHT, POS_WEIGHT
    from training.loop import check_same_objective
    common = [*GIMS, "--data", str(photo_folder), "--carhynet_weights", str(random_carhynet_dir),
              "--val_every", "100", *TINY, "--max_steps", "2"]
    for weights, term in ((["--pos_weight", "1", "--neg_weight", "0"], "pos"),
                          (["--pos_weight", "0", "--neg_weight", "2"], "neg")):
        out = tmp_path / term
        assert run([*common, "--output", str(out), *weights], tmp_path) == 0
        steps = [r for r in map(json.loads, (out / "log.jsonl").read_text().splitlines())
                 if "pos" in r]
        assert steps
        factor = float(weights[3]) if term == "neg" else 1.0
        for r in steps:
            assert r["loss"] == pytest.approx(factor * r[term], rel=1e-5)
    args = train.parse_args([*GIMS, "--data", str(photo_folder)])
    assert (args.pos_weight, args.neg_weight) == (POS_WEIGHT, NEG_WEIGHT)
    recorded = checkpoint.load(tmp_path / "pos" / "last.pt", "gims")["args"]
    with pytest.raises(ValueError, match="other training settings"):
        check_same_objective(train.parse_args([*common, "--pos_weight", "1"]), recorded)
    for flags, message in ((["--pos_weight", "-1"], "must be >= 0"),
                           (["--pos_weight", "0", "--neg_weight", "0"], "not both 0"),
                           (["--model", "carhynet", "--neg_weight", "1"], "--model gims only")):
        assert_refused([*GIMS, "--data", str(photo_folder), *flags], message, capsys)


def test_a_run_with_the_scale_input_from_an_xy_start(photo_folder, random_carhynet_dir,
                                                     tmp_path, capsys):
    """--keypoint_inputs xy_scale: an (x, y) matcher's checkpoint is a valid --init (widened);
    the run trains, exports a matcher that reads sizes, and the flag is checked."""
    from models.gnn_matcher import load_gnn_matcher_dir
    common = [*GIMS, "--data", str(photo_folder), "--carhynet_weights", str(random_carhynet_dir),
              "--val_every", "100", *TINY, "--max_steps", "2", "--warmup", "0"]
    assert run([*common, "--output", str(tmp_path / "xy"), "--max_steps", "1"], tmp_path) == 0
    out = tmp_path / "scale"
    assert run([*common, "--output", str(out), "--keypoint_inputs", "xy_scale",
                "--init", str(tmp_path / "xy" / "last.pt"), "--export", str(tmp_path / "w")],
               tmp_path) == 0
    model = load_gnn_matcher_dir(tmp_path / "w")
    assert model.config.keypoint_inputs == "xy_scale" and model.kenc[0].weight.shape[1] == 3
    capsys.readouterr()
    assert run([*common, "--output", str(out), "--resume", "--max_steps", "3",
                "--keypoint_inputs", "xy"], tmp_path) == 2
    assert "--resume with --keypoint_inputs xy, the run used xy_scale" in capsys.readouterr().err
    assert train.parse_args(["--output", str(out), "--resume"]).keypoint_inputs == "xy_scale"
    for flags in (["--pairs", "cache"], ["--model", "carhynet"]):
        assert_refused([*GIMS, "--data", str(photo_folder), "--keypoint_inputs", "xy_scale",
                        *flags], "--keypoint_inputs xy_scale needs --model gims", capsys)


def test_ctrl_c_saves_the_step_it_stops_after_and_the_resume_equals_a_whole_run(
        photo_folder, random_carhynet_dir, tmp_path, capsys, monkeypatch, python_sigint):
    """With --save_every 50 a bare KeyboardInterrupt at step 2 left nothing to resume from."""
    import os
    import signal
    from training import loop
    common = [*GIMS, "--data", str(photo_folder), "--carhynet_weights", str(random_carhynet_dir),
              "--val_every", "100", *TINY, "--save_every", "50", "--max_steps", "3"]
    assert run([*common, "--output", str(tmp_path / "whole")], tmp_path) == 0
    step = loop._accumulated_step
    calls = []

    def interrupted_step(*a, **kw):
        calls.append(1)
        if len(calls) == 2:                     # the terminal's Ctrl-C, in the middle of step 2
            os.kill(os.getpid(), signal.SIGINT)
        return step(*a, **kw)
    monkeypatch.setattr(loop, "_accumulated_step", interrupted_step)
    capsys.readouterr()
    assert run([*common, "--output", str(tmp_path / "cut")], tmp_path) == 130
    err = capsys.readouterr().err
    assert f"interrupted: step 2 is saved in {tmp_path / 'cut' / 'last.pt'}; continue with " \
           f"--resume" in err and "Traceback" not in err
    assert checkpoint.load(tmp_path / "cut" / "last.pt", "gims")["step"] == 2
    monkeypatch.setattr(loop, "_accumulated_step", step)
    assert run([*common, "--output", str(tmp_path / "cut"), "--resume"], tmp_path) == 0
    whole = checkpoint.load(tmp_path / "whole" / "last.pt", "gims")["model"]
    cut = checkpoint.load(tmp_path / "cut" / "last.pt", "gims")["model"]
    assert all(torch.equal(v, cut[k]) for k, v in whole.items())


def test_a_folder_that_holds_a_run_is_refused_unless_resumed_or_overwritten(
        photo_folder, random_carhynet_dir, tmp_path, capsys):
    """Starting again in it replaced its checkpoints and appended to its log, whose curves then
    spliced the two runs."""
    out = tmp_path / "run"
    common = [*GIMS, "--data", str(photo_folder), "--carhynet_weights", str(random_carhynet_dir),
              "--val_every", "100", *TINY, "--output", str(out)]
    assert run([*common, "--max_steps", "2"], tmp_path) == 0
    before = (out / "last.pt").read_bytes()
    capsys.readouterr()
    assert run([*common, "--max_steps", "1"], tmp_path) == 2
    assert f"error: {out} holds a run (last.pt, best.pt, log.jsonl, curves.png): continue it " \
           f"with --resume, or start over with --overwrite" in capsys.readouterr().err
    assert (out / "last.pt").read_bytes() == before
    assert run([*common, "--max_steps", "1", "--overwrite"], tmp_path) == 0
    steps = [json.loads(line)["step"] for line in open(out / "log.jsonl") if "loss" in line]
    assert steps == [1] and checkpoint.load(out / "last.pt", "gims")["step"] == 1
    assert_refused([*common, "--resume", "--overwrite"], "--overwrite starts a run over", capsys)


def test_export_only_builds_the_model_the_run_trained(photo_folder, random_carhynet_dir,
                                                     tmp_path, capsys):
    """Built from the command's defaults, a gcn run's export failed with torch's state_dict
    report, and the export recorded the default weights/car_hynet.pt as the matcher's CAR-HyNet."""
    from common.fingerprints import file_sha1
    from models.gnn_matcher import load_gnn_matcher_dir
    out = tmp_path / "gcn"
    assert run([*GIMS, "--data", str(photo_folder), "--carhynet_weights", str(random_carhynet_dir),
                "--aggregator", "gcn", "--matcher_init", "random", "--val_every", "100", *TINY,
                "--max_steps", "1", "--output", str(out)], tmp_path) == 0
    capsys.readouterr()
    assert run(["--model", "gims", "--output", str(out), "--export", str(tmp_path / "w"),
                "--export_only", "--export_checkpoint", "last.pt"], tmp_path) == 0
    said = capsys.readouterr().out
    assert "note: exporting with the run's --aggregator gcn (this command's: mean)" in said
    assert "--carhynet_weights" in said and "--matcher_init random" in said
    model = load_gnn_matcher_dir(tmp_path / "w")
    assert model.config.aggregator == "gcn"
    assert model.meta["carhynet_sha1"] == file_sha1(random_carhynet_dir / "car_hynet.pt")


def test_a_matcher_run_keeps_the_carhynet_it_trained_on(photo_folder, random_carhynet_dir,
                                                        tmp_path, capsys):
    """The run records its CAR-HyNet's sha1: an export after car_hynet.pt was replaced names
    the one the matcher trained on (so loading the two together still warns), and a resume on
    the replaced one is refused."""
    import shutil
    from common.fingerprints import file_sha1
    from models.gnn_matcher import load_gnn_matcher
    from models.weights import save_carhynet
    carhynet = tmp_path / "carhynet"
    shutil.copytree(random_carhynet_dir, carhynet)
    trained_on = file_sha1(carhynet / "car_hynet.pt")
    out = tmp_path / "run"
    assert run([*GIMS, "--data", str(photo_folder), "--carhynet_weights", str(carhynet),
                "--val_every", "100", *TINY, "--max_steps", "1", "--output", str(out)],
               tmp_path) == 0
    torch.manual_seed(5)
    save_carhynet(CARHyNet(), carhynet / "car_hynet.pt")     # retrained since
    capsys.readouterr()
    assert run(["--output", str(out), "--export", str(tmp_path / "w"), "--export_only",
                "--export_checkpoint", "last.pt"], tmp_path) == 0
    assert "trained on another CAR-HyNet" in capsys.readouterr().out
    assert load_gnn_matcher(tmp_path / "w" / "gims_matcher.pt").meta["carhynet_sha1"] \
        == trained_on
    assert run(["--output", str(out), "--resume", "--max_steps", "2"], tmp_path) == 2
    err = capsys.readouterr().err
    assert "is not the CAR-HyNet the run trained on" in err and err.count("\n") == 1
    assert checkpoint.load(out / "last.pt", "gims")["step"] == 1


def test_a_checkpoint_without_its_model_state_is_one_line(tmp_path, capsys):
    torch.save({"model_name": "gims", "args": {}, "step": 1, "best": 0.0}, tmp_path / "best.pt")
    assert train.main(["--model", "gims", "--output", str(tmp_path), "--export",
                       str(tmp_path / "w"), "--export_only"]) == 2
    assert capsys.readouterr().err == f"error: checkpoint {tmp_path / 'best.pt'} holds no " \
                                      f"model state\n"


class _Payload:
    """Unpickling this calls marker.touch(): the code a checkpoint can carry."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


@pytest.mark.parametrize("command", [["--export_only"], ["--resume", "--max_steps", "2"]])
def test_a_run_checkpoint_holding_code_is_refused_unread(tmp_path, capsys, command):
    """last.pt / best.pt are plain data: the safe loader reads them, as it does --init files;
    one with other objects is refused in one line before anything in it runs, unless
    --trust_checkpoint."""
    marker = tmp_path / "ran"
    ckpt = {"model_name": "gims", "args": {"model": "gims"}, "step": 1, "best": 0.0,
            "extra": _Payload(marker)}
    for name in ("best.pt", "last.pt"):
        torch.save(ckpt, tmp_path / name)
    assert train.main(["--model", "gims", "--output", str(tmp_path), "--export",
                       str(tmp_path / "w"), *command]) == 2
    err = capsys.readouterr().err
    assert not marker.exists()
    assert err.startswith(f"error: checkpoint {tmp_path}") and "--trust_checkpoint" in err
    assert len(err.strip().splitlines()) == 1
    # Trusted, it is unpickled (and then refused for what it lacks).
    assert train.main(["--model", "gims", "--output", str(tmp_path), "--export",
                       str(tmp_path / "w"), "--export_only", "--trust_checkpoint"]) == 2
    assert marker.exists() and "holds no model state" in capsys.readouterr().err


def test_temporaries_of_a_killed_save_are_removed_when_the_run_starts_again(tmp_path):
    for name in (".last.pt.a1b2c3.pt", ".best.pt.zz.pt", "last.pt", "notes.pt"):
        (tmp_path / name).write_bytes(b"x")
    removed = checkpoint.remove_stale_temporaries(tmp_path)
    assert sorted(p.name for p in removed) == [".best.pt.zz.pt", ".last.pt.a1b2c3.pt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt", "notes.pt"]


def test_cached_carhynet_batches_resume_at_the_same_batch(photo_folder, tmp_path):
    from training.tasks import CARHyNetTask
    args = train.parse_args([*CARHYNET, "--pairs", "cache", "--data", str(photo_folder),
                             "--cache", str(tmp_path / "cache"), *TINY])
    args.train_dir, args.val_dir = train.prepare_data(args)
    task = CARHyNetTask(args, args.train_dir, args.val_dir)
    full = list(task.batches(0, 0, 1))
    later = list(task.batches(0, 0, 1, start=1))
    assert len(full) >= 2 and len(later) == len(full) - 1
    for (a, p), (a2, p2) in zip(full[1:], later):
        assert torch.equal(a, a2) and torch.equal(p, p2)


def test_a_carhynet_batch_without_two_positives_is_a_zero_step_not_a_crash():
    """Blank or tiny images give batches of 0 or 1 true correspondences, where HyNet's loss
    has no in-batch negative: a zero loss that still reaches every parameter (DDP)."""
    from models.carhynet import CARHyNet
    from training.tasks import CARHyNetTask
    task = CARHyNetTask(SimpleNamespace(pairs_per_batch=1, margin=1.2))
    model = CARHyNet()
    for n in (0, 1):
        patches = torch.zeros(n, 3, 32, 32, dtype=torch.uint8)
        loss, scalars = task.loss(model, (patches, patches), "cpu")
        loss.backward()
        assert float(loss) == 0.0 and scalars == {"skipped": 1.0}
        assert all(p.grad is not None and not p.grad.any() for p in model.parameters())


def test_resumed_matcher_run_equals_an_uninterrupted_one(photo_folder, random_carhynet_dir, tmp_path):
    """Model, optimiser, schedule, data position and RNG all come back from last.pt."""
    common = [*GIMS, "--data", str(photo_folder), "--carhynet_weights", str(random_carhynet_dir),
              "--val_every", "100", *TINY]
    assert run([*common, "--output", str(tmp_path / "whole"), "--max_steps", "3"], tmp_path) == 0
    assert run([*common, "--output", str(tmp_path / "cut"), "--max_steps", "2"], tmp_path) == 0
    # the bare resume: every flag it leaves out is the run's own (train.take_run_flags)
    assert run(["--output", str(tmp_path / "cut"), "--max_steps", "3", "--resume"],
               tmp_path) == 0
    whole = checkpoint.load(tmp_path / "whole" / "last.pt", "gims")
    cut = checkpoint.load(tmp_path / "cut" / "last.pt", "gims")
    assert whole["step"] == cut["step"] == 3
    for k, v in whole["model"].items():
        assert torch.equal(v, cut["model"][k]), k
    for a, b in zip(whole["optimizer"]["state"].values(), cut["optimizer"]["state"].values()):
        assert torch.equal(a["exp_avg_sq"], b["exp_avg_sq"])
    assert whole["scheduler"]["last_epoch"] == cut["scheduler"]["last_epoch"]
    losses = [[json.loads(line)["loss"] for line in open(tmp_path / name / "log.jsonl")
               if "loss" in line] for name in ("whole", "cut")]
    assert losses[0] == losses[1]
    # the best score is only comparable under the same validation pairs
    assert run([*common, "--output", str(tmp_path / "cut"), "--max_steps", "4", "--resume",
                "--val_seeds", "0", "1"], tmp_path) == 2
    assert checkpoint.load(tmp_path / "cut" / "last.pt", "gims")["step"] == 3
    # a run's own checkpoint is plain data: --init takes it without --trust_checkpoint
    assert run([*common, "--output", str(tmp_path / "again"), "--max_steps", "1", "--lr", "0",
                "--init", str(tmp_path / "whole" / "last.pt")], tmp_path) == 0
    again = checkpoint.load(tmp_path / "again" / "last.pt", "gims")
    assert set(again["model"]) == set(whole["model"])
    for k, v in whole["model"].items():
        if not k.endswith(BATCHNORM_STATISTICS):
            assert torch.equal(v, again["model"][k]), k


@pytest.fixture(scope="module")
def full_size_folder(tmp_path_factory):
    """Four scikit-image photographs at their own size (a validation pair with real matches)."""
    from skimage import data
    folder = tmp_path_factory.mktemp("full")
    for name in ("astronaut", "coffee", "chelsea", "rocket"):
        cv2.imwrite(str(folder / f"{name}.png"),
                    cv2.cvtColor(getattr(data, name)(), cv2.COLOR_RGB2BGR))
    return folder


def test_a_run_that_wrecks_the_matcher_still_exports_its_start(full_size_folder, tmp_path):
    """Step 0 (the descriptor-preserving init) is validated and kept unless beaten."""
    from models.gnn_matcher import load_gnn_matcher
    from models.weights import WEIGHTS_DIR
    out, weights = tmp_path / "run", tmp_path / "w"
    # The shipped CAR-HyNet, so that the init finds correct matches worth keeping.
    assert run([*GIMS, "--data", str(full_size_folder), "--carhynet_weights", str(WEIGHTS_DIR),
                "--output", str(out), "--max_steps", "2", "--val_every", "1", "--lr", "10",
                "--val_keypoints", "1024", "--export", str(weights), *TINY], tmp_path) == 0
    val = {json.loads(line)["step"]: json.loads(line)["validation"]
           for line in open(out / "log.jsonl") if "validation" in line}
    assert sorted(val) == [0, 1, 2]
    assert val[0]["correct"] > max(val[1]["correct"], val[2]["correct"])
    # the matches within 1 px, a part of the GT-correct ones (3 px), per threshold and pair
    assert 0 < val[0]["precise"] <= val[0]["correct"]
    for v in val.values():
        for t, scores in v["by_threshold"].items():
            pairs = v["per_pair"][t]
            assert scores["precise"] == pytest.approx(np.mean(pairs["precise"]))
            assert all(0 <= p <= c for p, c in zip(pairs["precise"], pairs["correct"]))
    exported = load_gnn_matcher(weights / "gims_matcher.pt")
    assert exported.meta["step"] == 0
    assert exported.meta["best_val_score"] >= val[0]["score"]
    # What was shipped is still the descriptor matcher: log-Sinkhorn over 12.5 cos.
    from models.sinkhorn import log_optimal_transport
    from test_gnn_matcher import image, pair_data
    gen = torch.Generator().manual_seed(0)
    data = pair_data(image(50, gen), image(40, gen))
    with torch.no_grad():
        got = exported(data)["log_assignment"]
    cos = data["descriptors0"] @ data["descriptors1"].t()
    want = log_optimal_transport(12.5 * cos, torch.tensor(1.0), exported.sinkhorn_steps())
    torch.testing.assert_close(got, want, atol=0.05, rtol=0)


def test_a_step_on_the_matcher_task_loss_lowers_it():
    """The loss train.py minimises has the right sign and reaches the parameters: one small
    SGD step along MatcherTask.loss's gradient lowers that loss on the same pair (a task
    returning the loss with its gradient reversed passed every run-level test)."""
    from models.gnn_matcher import GNNMatcher
    from models.matcher_init import descriptor_preserving_init_
    from datasets.online_pairs import build_training_pair
    from training.tasks import MatcherTask
    gen = np.random.default_rng(0)
    kpts0 = gen.uniform(10, 140, (60, 2)).astype(np.float32)
    desc0 = gen.normal(size=(60, 128)).astype(np.float32)
    shift = np.array([5.0, 3.0], np.float32)
    record = dict(H=np.array([[1, 0, 5], [0, 1, 3], [0, 0, 1]], np.float64), size=(160, 120),
                  kpts0=kpts0, desc0=desc0, kpts1=np.flipud(kpts0 + shift).copy(),
                  desc1=np.flipud(desc0 + gen.normal(scale=0.8, size=desc0.shape)).copy())
    pair = build_training_pair(record, 60, "delaunay", {})
    assert (pair["gt0"] >= 0).sum() > 30          # mutual partners within 3 px
    torch.manual_seed(0)
    model = descriptor_preserving_init_(GNNMatcher({"sage_backend": "torch"})).train()
    task = MatcherTask.__new__(MatcherTask)   # loss() reads only the loss options of args
    task.args = SimpleNamespace()
    before, _ = task.loss(model, pair, "cpu")
    before.backward()
    with torch.no_grad():
        for p in model.parameters():
            if p.grad is not None:
                p -= 1e-5 * p.grad
        after, _ = task.loss(model, pair, "cpu")
    assert float(after) < float(before) - 0.05, (float(before), float(after))   # 2.52 -> 2.29


def test_a_short_run_from_the_start_keeps_its_validation_score(full_size_folder, tmp_path):
    """Issue #10's property: from the descriptor-preserving start, under its own defaults
    (Adam 1e-5, no decay, DEVIATIONS M15), a short run trains (the weights move) and no
    validation after step 0 scores below step 0's. Its counterpart, a learning rate that
    wrecks the start, is the test above: there the score does fall."""
    from models.weights import WEIGHTS_DIR
    out = tmp_path / "run"
    assert run([*GIMS, "--data", str(full_size_folder), "--carhynet_weights", str(WEIGHTS_DIR),
                "--output", str(out), "--max_steps", "4", "--val_every", "2",
                "--val_keypoints", "1024", *TINY], tmp_path) == 0
    val = {json.loads(line)["step"]: json.loads(line)["validation"]
           for line in open(out / "log.jsonl") if "validation" in line}
    assert sorted(val) == [0, 2, 4]
    assert val[0]["correct"] > 50          # a start worth keeping on this pair
    for step in (2, 4):
        assert val[step]["score"] >= val[0]["score"], (step, val[step], val[0])
    last = checkpoint.load(out / "last.pt", "gims")
    assert last["step"] == 4 and float(last["model"]["bin_score"]) != 1.0   # it did train


def test_optimisers_and_the_fan_in_rule():
    from torch import nn

    from training.optim import make_optimizer, make_scheduler
    net = nn.Sequential(nn.Conv1d(8, 16, 1), nn.ReLU(), nn.Linear(3, 4))
    opt = make_optimizer(net, 1e-3, 0.0, "adam_fanin")
    lrs = {tuple(p.shape): g["lr"] for g in opt.param_groups for p in g["params"]}
    assert lrs[(16, 8, 1)] == pytest.approx(1e-3 / 8) and lrs[(4, 3)] == pytest.approx(1e-3 / 3)
    assert lrs[(16,)] == lrs[(4,)] == 1e-3                       # biases keep lr
    sched = make_scheduler(opt, 4, 10, "constant")               # warm-up scales every group
    assert opt.param_groups[0]["lr"] == pytest.approx(1e-3 / 8 / 4)
    opt.step()                                                  # no gradients: moves nothing
    sched.step()
    assert opt.param_groups[-1]["lr"] == pytest.approx(1e-3 / 2)
    assert isinstance(make_optimizer(net, 1e-2, 0.0, "sgd"), torch.optim.SGD)
    with pytest.raises(ValueError, match="unknown optimiser"):
        make_optimizer(net, 1e-3, 0.0, "lion")


def test_group_learning_rates_and_freezing():
    from training.optim import make_optimizer, parse_group_lrs
    from models.gnn_matcher import GNNMatcher
    from torch import nn
    assert parse_group_lrs(["bin_score=1e-2", "sage=0"]) == {"bin_score": 1e-2, "sage": 0.0}
    for bad in (["bin_score"], ["bin_score=-1"], ["=1"], ["sage=fast"]):
        with pytest.raises(ValueError, match="NAME=LR"):
            parse_group_lrs(bad)
    net = GNNMatcher()
    frozen = {"sage": 0, "kenc": 0, "gnn": 0, "final_proj": 0}
    opt = make_optimizer(net, 1e-5, 0.0, "adam", {"bin_score": 2e-2, **frozen})
    assert [g["lr"] for g in opt.param_groups] == [2e-2]
    assert opt.param_groups[0]["params"] == [net.bin_score]
    assert not any(p.requires_grad for n, p in net.named_parameters() if n != "bin_score")
    net = nn.Sequential(nn.Linear(3, 4), nn.Linear(4, 2))    # children are named '0', '1'
    opt = make_optimizer(net, 1e-3, 1e-4, "adam", {"1": 5e-2})
    lrs = {tuple(p.shape): (g["lr"], g["weight_decay"]) for g in opt.param_groups
           for p in g["params"]}
    assert lrs[(4, 3)] == (1e-3, 1e-4) and lrs[(2, 4)] == (5e-2, 1e-4)   # decay kept
    assert lrs[(4,)] == (1e-3, 0.0) and lrs[(2,)] == (5e-2, 0.0)
    with pytest.raises(ValueError, match="no parameter group bin_scor"):
        make_optimizer(net, 1e-3, 0.0, "adam", {"bin_scor": 1.0})
    with pytest.raises(ValueError, match="froze every parameter"):
        make_optimizer(nn.Linear(2, 2), 1e-3, 0.0, "adam", {"weight": 0, "bias": 0})


def test_group_learning_rates_of_submodules():
    """A dotted name sets one submodule's rate; the most specific name wins, and
    'gnn.layers.1' does not hold 'gnn.layers.17'."""
    from training.optim import group_of, make_optimizer
    from models.gnn_matcher import GNNMatcher
    assert group_of("gnn.layers.17.mlp.2.weight", ["gnn", "gnn.layers.1", "gnn.layers.17"]) \
        == "gnn.layers.17"
    assert group_of("gnn.layers.17.mlp.2.weight", ["gnn.layers.1"]) is None
    assert group_of("bin_score", ["bin_score", "bin"]) == "bin_score"
    net = GNNMatcher()
    opt = make_optimizer(net, 1e-4, 0.0, "sgd", {"sage": 0, "kenc": 0, "final_proj": 0,
                                                  "bin_score": 1e-2, "gnn": 0,
                                                  "gnn.layers.17": 3e-4})
    trained = {n for n, p in net.named_parameters() if p.requires_grad}
    assert trained == {"bin_score"} | {n for n, _ in net.named_parameters()
                                       if n.startswith("gnn.layers.17.")}
    lrs = {g["lr"] for g in opt.param_groups}
    assert lrs == {1e-2, 3e-4}
    with pytest.raises(ValueError, match="no parameter group gnn.layers.99"):
        make_optimizer(GNNMatcher(), 1e-3, 0.0, "adam", {"gnn.layers.99": 0})


def test_a_run_that_trains_only_the_bin_score(photo_folder, random_carhynet_dir, tmp_path, capsys):
    common = [*GIMS, "--data", str(photo_folder), "--carhynet_weights", str(random_carhynet_dir),
              "--val_every", "100", *TINY, "--max_steps", "2", "--warmup", "0"]
    only_bin = ["--group_lr", "bin_score=0.1", "sage=0", "kenc=0", "gnn=0", "final_proj=0"]
    assert run([*common, "--output", str(tmp_path / "bin"), *only_bin], tmp_path) == 0
    assert run([*common, "--output", str(tmp_path / "still"), "--lr", "0"], tmp_path) == 0
    start = checkpoint.load(tmp_path / "still" / "last.pt", "gims")["model"]  # same seed, lr 0
    last = checkpoint.load(tmp_path / "bin" / "last.pt", "gims")["model"]
    assert float(last["bin_score"]) != float(start["bin_score"])
    assert all(torch.equal(v, start[k]) for k, v in last.items() if k != "bin_score"
               and not k.endswith(BATCHNORM_STATISTICS))
    assert run([*common, "--output", str(tmp_path / "typo"), "--group_lr", "bin=1"],
               tmp_path) == 2
    err = capsys.readouterr().err
    assert "no parameter group bin" in err and "Traceback" not in err


def test_bn_frozen_keeps_the_batchnorm_statistics(photo_folder, random_carhynet_dir, tmp_path):
    """--bn_frozen: BatchNorm normalises with (and keeps) its running statistics through
    training and validation; without it, training moves them."""
    common = [*GIMS, "--data", str(photo_folder), "--carhynet_weights", str(random_carhynet_dir),
              "--val_every", "1", *TINY, "--max_steps", "2", "--warmup", "0"]
    for flag in ([], ["--bn_frozen"]):
        out = tmp_path / ("frozen" if flag else "free")
        assert run([*common, "--output", str(out), *flag], tmp_path) == 0
        state = checkpoint.load(out / "last.pt", "gims")["model"]
        means = [v for k, v in state.items() if k.endswith("running_mean")]
        assert means
        fresh = all(torch.equal(m, torch.zeros_like(m)) for m in means)
        assert fresh is bool(flag)


def test_matcher_validation_over_several_warp_seeds(photo_folder, random_carhynet_dir, tmp_path,
                                                    capsys):
    """--val_seeds 0 1: the validation images under both seeds' warps, seed 0's pairs first."""
    from models.weights import load_carhynet
    from training.matcher_validation import MatcherValidation
    common = dict(count=1, max_keypoints=64, cache_root=tmp_path / "cache", heldout=1, val=1)
    carhynet = load_carhynet(random_carhynet_dir)
    one = MatcherValidation(photo_folder, carhynet, "fp", seeds=(0,), **common)
    two = MatcherValidation(photo_folder, carhynet, "fp", seeds=(0, 1), **common)
    assert len(one.pairs) == 1 and len(two.pairs) == 2
    assert two.pairs[0] == one.pairs[0] and two.pairs[0].name == two.pairs[1].name
    assert not np.allclose(two.items[0][3], two.items[1][3])      # another homography
    assert_refused([*GIMS, "--data", str(photo_folder), "--val_seeds", "1", "1"],
                   "--val_seeds must not repeat a seed", capsys)


def test_matcher_validation_with_the_refinement_scores_refined_ends(photo_folder,
                                                                     random_carhynet_dir, tmp_path,
                                                                     monkeypatch):
    """--val_refine: the validation keeps each image in grey and scores the refined matches;
    a run validated one way cannot be resumed under the other."""
    from models.gnn_matcher import GNNMatcher
    from models.matcher_init import descriptor_preserving_init_
    from models.weights import load_carhynet
    from training.loop import check_same_validation
    from training.matcher_validation import MatcherValidation
    common = dict(count=1, max_keypoints=64, cache_root=tmp_path / "cache", heldout=1, val=1,
                  thresholds=(0.02,))
    carhynet = load_carhynet(random_carhynet_dir)
    plain = MatcherValidation(photo_folder, carhynet, "fp", **common)
    refined = MatcherValidation(photo_folder, carhynet, "fp", refine=True, **common)
    assert plain.items[0][1].gray is None and refined.items[0][1].gray is not None
    import matching.pipeline as pipeline
    calls = []
    refine = pipeline.refine_matches
    monkeypatch.setattr(pipeline, "refine_matches",
                        lambda *a, **k: calls.append(len(a[2])) or refine(*a, **k))
    net = descriptor_preserving_init_(GNNMatcher())
    a = plain(net)["by_threshold"]["t0.02"]
    assert calls == []
    b = refined(net)["by_threshold"]["t0.02"]
    assert calls and max(calls) > 0            # the scored ends are the refined ones
    assert np.isfinite([a["auc5"], b["auc5"]]).all()
    args = train.parse_args([*GIMS, "--data", str(photo_folder), "--val_refine"])
    with pytest.raises(ValueError, match="val_refine False -> True"):
        check_same_validation(args, {})                  # a run from before the flag: unrefined
    check_same_validation(args, {"val_refine": True})


def test_grown_cache_is_the_folder_train_builds_and_resumes(photo_folder, random_carhynet_dir,
                                                            tmp_path):
    """datasets.grow_pair_cache writes train.py's own cache folder (same key, same pairs), each
    file complete with stamped descriptors; a rerun writes only what is missing or stale, and
    the trainer reads the grown folder without describing it again."""
    from datasets import grow_pair_cache
    from datasets.pair_cache import build_cache, carhynet_fingerprint, has_descriptors
    common = ["--data", str(photo_folder), "--size", "160", "120", "--max_keypoints", "96",
              "--heldout", "1", "--val", "1", "--carhynet_weights", str(random_carhynet_dir)]
    assert grow_pair_cache.main([*common, "--cache", str(tmp_path / "grown")]) == 0
    grown = next((tmp_path / "grown" / "train").iterdir())
    files = sorted(grown.glob("*.npz"))
    assert len(files) == 5                                  # 7 photos, 1 held out, 1 val
    fp = carhynet_fingerprint(random_carhynet_dir)
    assert all(has_descriptors(f, fp, 96) for f in files)
    assert not has_descriptors(files[0], fp, 128) and not has_descriptors(files[0], "x" * 12, 96)

    paths = grow_pair_cache.training_paths(grow_pair_cache.parse_args(common))
    built = build_cache(paths, tmp_path / "built" / "train", seed=0, size=(160, 120),
                        max_keypoints=96, workers=1)
    assert built.name == grown.name
    for a, b in zip(files, sorted(built.glob("*.npz"))):
        with np.load(a) as za, np.load(b) as zb:
            for key in ("kpts0", "kpts1", "gt0", "gt1", "H", "patches1"):
                np.testing.assert_array_equal(za[key], zb[key])
            assert not has_descriptors(b, fp, 96)           # build_cache leaves them to train.py

    files[1].unlink()                                       # a pair never written
    files[2].write_bytes(b"broken")                         # a half-copied file
    stamps = {f: f.stat().st_mtime_ns for f in files[3:]}
    assert grow_pair_cache.main([*common, "--cache", str(tmp_path / "grown")]) == 0
    assert all(has_descriptors(f, fp, 96) for f in files)
    assert all(f.stat().st_mtime_ns == t for f, t in stamps.items())   # complete ones kept

    stamps = {f: f.stat().st_mtime_ns for f in files}
    assert run(["--model", "gims", "--data", str(photo_folder), "--output", str(tmp_path / "g"),
                "--max_steps", "1", "--val_every", "5", "--carhynet_weights",
                str(random_carhynet_dir), "--use_cache", str(grown), str(grown), *TINY],
               tmp_path) == 0
    assert all(f.stat().st_mtime_ns == t for f, t in stamps.items())   # nothing re-described

    # a pair added after training started, by another network, stops training with one line
    import argparse
    from datasets.errors import DatasetError
    from models.weights import save_carhynet
    from training.tasks import MatcherTask
    other = tmp_path / "other"
    other.mkdir()
    torch.manual_seed(1)
    save_carhynet(CARHyNet(), other / "car_hynet.pt")
    args = argparse.Namespace(pairs="cache", limit=0, seed=0, carhynet_weights=str(other),
                              max_keypoints=96, graph="delaunay", positive_px=3.0)
    with pytest.raises(DatasetError, match="descriptors are not from"):
        next(MatcherTask(args, grown).batches(0, 0, 1))


def test_grow_pair_cache_bad_input(tmp_path, capsys):
    from datasets import grow_pair_cache
    assert grow_pair_cache.main(["--data", str(tmp_path / "none"), "--cache", str(tmp_path)]) == 2
    assert "error: image source not found" in capsys.readouterr().err
    (tmp_path / "photos").mkdir()
    cv2.imwrite(str(tmp_path / "photos" / "a.jpg"), np.full((60, 80, 3), 128, np.uint8))
    assert grow_pair_cache.main(["--data", str(tmp_path / "photos"), "--cache",
                                 str(tmp_path / "c"), "--heldout", "1", "--val", "0"]) == 2
    assert "cannot give 1 held out" in capsys.readouterr().err
    assert grow_pair_cache.main(["--data", str(tmp_path / "photos"), "--cache",
                                 str(tmp_path / "c"), "--heldout", "0", "--val", "0",
                                 "--carhynet_weights", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
    (tmp_path / "a_file").write_text("x")
    for flags in (["--max_keypoints", "-5"], ["--limit", "-8"], ["--threads", "0"],
                  ["--size", "0", "0"], ["--heldout", "-3"],
                  ["--cache", str(tmp_path / "a_file")]):
        with pytest.raises(SystemExit) as exit_:
            grow_pair_cache.parse_args(["--data", str(tmp_path / "photos"), *flags])
        assert exit_.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: {flags[0]}") and err.count("\n") == 1, err


def test_an_interrupted_record_write_leaves_no_temporary_file(tmp_path, monkeypatch):
    from datasets import pair_cache

    def interrupted(file, **arrays):
        file.write(b"half")
        raise KeyboardInterrupt
    monkeypatch.setattr(np, "savez", interrupted)
    with pytest.raises(KeyboardInterrupt):
        pair_cache.save_record({"a": np.zeros(3)}, tmp_path / "000000.npz")
    assert list(tmp_path.iterdir()) == []


def test_two_writers_of_one_cached_pair_do_not_share_a_temporary_file(tmp_path, monkeypatch):
    """A second writer that finishes while the first is mid-write (grow_pair_cache beside a
    train.py on one cache): both succeed, the file reads back whole, no temporary is left.
    They shared 'NNNNNN.tmp.npz' and the first one's rename failed."""
    from datasets import pair_cache
    target = tmp_path / "000003.npz"
    savez = np.savez
    nested = []

    def with_another_writer(file, **arrays):
        if not nested:
            nested.append(1)
            pair_cache.save_record({"a": np.ones(3)}, target)     # the other process
        savez(file, **arrays)
    monkeypatch.setattr(np, "savez", with_another_writer)
    pair_cache.save_record({"a": np.zeros(3)}, target)
    assert [p.name for p in tmp_path.iterdir()] == ["000003.npz"]
    assert pair_cache.read_record(target)["a"].tolist() == [0, 0, 0]


# --- gradient accumulation (--accumulate K) ---------------------------------------------------

class _SquareTask:
    """A toy task: the loss of batch x is mean((w · x)²)."""

    def loss(self, model, batch, device):
        loss = (model(batch) ** 2).mean()
        return loss, {"size": float(batch.shape[0])}


def test_an_accumulated_step_follows_the_mean_gradient_of_its_batches():
    from training.loop import _accumulated_step
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1, bias=False)
    start = model.weight.detach().clone()
    group = [torch.randn(4, 3), torch.randn(2, 3), torch.randn(5, 3)]
    expected = torch.zeros_like(start)
    for x in group:
        w = start.clone().requires_grad_(True)
        ((x @ w.T) ** 2).mean().backward()
        expected += w.grad / len(group)
    opt = torch.optim.SGD(model.parameters(), lr=1.0)
    args = SimpleNamespace(bf16=False, clip_grad=1e9)
    loss, scalars = _accumulated_step(model, model, opt, _SquareTask(), group, "cpu", args, 1)
    torch.testing.assert_close(model.weight.detach(), start - expected)
    with torch.no_grad():
        losses = [float(((x @ start.T) ** 2).mean()) for x in group]
    assert loss == pytest.approx(sum(losses) / 3)
    assert scalars == {"size": pytest.approx(11 / 3)}


@pytest.mark.parametrize("clip, shrinks", [(0.0, False), (1e-3, True)])
def test_clip_grad_zero_leaves_the_gradient_as_it_is(clip, shrinks):
    """--clip_grad 0 is the reference's unclipped step; a small bound shortens it."""
    from training.loop import _accumulated_step
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1, bias=False)
    start = model.weight.detach().clone()
    group = [10 * torch.randn(4, 3)]
    w = start.clone().requires_grad_(True)
    ((group[0] @ w.T) ** 2).mean().backward()
    opt = torch.optim.SGD(model.parameters(), lr=1.0)
    _accumulated_step(model, model, opt, _SquareTask(), group, "cpu",
                      SimpleNamespace(bf16=False, clip_grad=clip), 1)
    step = (start - model.weight.detach()).norm()
    assert (float(step) < float(w.grad.norm()) * 0.5) == shrinks
    if not shrinks:
        torch.testing.assert_close(model.weight.detach(), start - w.grad)


class _GrowingTask(_SquareTask):
    """A toy task over a pair cache that holds ``size`` batches, a number the test raises."""
    model_name = "toy"

    def __init__(self, size: int):
        self.size = size

    def build_model(self):
        return torch.nn.Linear(3, 1, bias=False)

    def steps_per_epoch(self, world: int) -> int:
        return self.size // world

    def batches(self, epoch: int, rank: int, world: int, start: int = 0):
        for i in range(start, self.size):
            yield torch.full((2, 3), 0.1 * epoch + 0.01 * i)


def _toy_args(out, **overrides):
    args = dict(output=str(out), seed=0, lr=1e-3, weight_decay=0.0, optimizer="sgd",
                group_lr=None, warmup=0, schedule="cosine", resume=False, init=None,
                val_every=0, log_every=1, save_every=1, max_steps=0, epochs=2, accumulate=1,
                bf16=False, clip_grad=1e9, bn_frozen=False, val_seeds=(0,))
    args.update(overrides)
    return SimpleNamespace(**args)


def test_a_run_on_a_growing_cache_keeps_the_length_it_began_with(tmp_path, capsys):
    """--epochs becomes steps once: a resume after the cache grew keeps that length (and so
    its schedule), says so in one line, and only more --epochs or --max_steps change it."""
    from training.loop import train as train_loop
    out = tmp_path / "run"
    out.mkdir()
    task = _GrowingTask(3)
    train_loop(0, 1, "cpu", _toy_args(out, max_steps=0), task)
    first = checkpoint.load(out / "last.pt", "toy")
    assert first["step"] == first["total_steps"] == 6           # 2 epochs of 3

    ckpt = dict(first, step=2, epoch=0, batch_in_epoch=2)        # as if stopped at step 2
    ckpt["scheduler"] = dict(first["scheduler"], last_epoch=2, _step_count=3)
    torch.save(ckpt, out / "last.pt")
    task.size = 5                                                # the cache grew meanwhile
    train_loop(0, 1, "cpu", _toy_args(out, resume=True), task)
    resumed = checkpoint.load(out / "last.pt", "toy")
    assert resumed["step"] == resumed["total_steps"] == 6         # not 2 x 5
    assert "the run stops at step 6" in capsys.readouterr().out
    # steps 3-6 had the first run's learning rates: the cosine schedule did not stretch
    lrs = {}
    for line in open(out / "log.jsonl"):
        record = json.loads(line)
        lrs.setdefault(record["step"], []).append(record["lr"])
    assert all(len(lrs[s]) == 2 and lrs[s][0] == pytest.approx(lrs[s][1]) for s in (3, 4, 5, 6))
    assert lrs[4][0] > 0

    train_loop(0, 1, "cpu", _toy_args(out, resume=True, epochs=3), task)
    assert checkpoint.load(out / "last.pt", "toy")["step"] == 15  # more epochs: counted anew
    train_loop(0, 1, "cpu", _toy_args(out, resume=True, epochs=3, max_steps=17), task)
    assert checkpoint.load(out / "last.pt", "toy")["step"] == 17


def test_accumulated_matcher_run_resumes_exactly_and_refuses_another_k(
        photo_folder, random_carhynet_dir, tmp_path):
    common = [*GIMS, "--data", str(photo_folder), "--carhynet_weights", str(random_carhynet_dir),
              "--val_every", "100", "--accumulate", "2", *TINY]
    assert run([*common, "--output", str(tmp_path / "whole"), "--max_steps", "2"], tmp_path) == 0
    assert run([*common, "--output", str(tmp_path / "cut"), "--max_steps", "1"], tmp_path) == 0
    cut = checkpoint.load(tmp_path / "cut" / "last.pt", "gims")
    assert (cut["step"], cut["batch_in_epoch"]) == (1, 2)     # 2 pairs per step
    assert run([*common, "--output", str(tmp_path / "cut"), "--max_steps", "2", "--resume"],
               tmp_path) == 0
    whole = checkpoint.load(tmp_path / "whole" / "last.pt", "gims")
    cut = checkpoint.load(tmp_path / "cut" / "last.pt", "gims")
    assert whole["step"] == cut["step"] == 2
    assert whole["batch_in_epoch"] == cut["batch_in_epoch"]
    for k, v in whole["model"].items():
        assert torch.equal(v, cut["model"][k]), k
    # the stored position counts pairs, so K cannot change under --resume
    assert run([*common, "--accumulate", "1", "--output", str(tmp_path / "cut"),
                "--max_steps", "3", "--resume"], tmp_path) == 2
    assert checkpoint.load(tmp_path / "cut" / "last.pt", "gims")["step"] == 2
    with pytest.raises(SystemExit) as refused:
        run([*common, "--output", str(tmp_path / "bad"), "--accumulate", "0"], tmp_path)
    assert refused.value.code == 2
    # more pairs per step than an epoch holds: a clear error, not an endless loop
    assert run([*common, "--output", str(tmp_path / "big"), "--max_steps", "1",
                "--accumulate", "100"], tmp_path) == 2


def test_resume_refuses_another_optimiser_or_loss_but_not_another_precision(
        photo_folder, random_carhynet_dir, tmp_path, capsys):
    """A resume restores the optimiser and schedule, so a new --lr would be silently ignored and
    a new loss flag would mix two objectives in one run: both are refused in one line. --bf16,
    --threads and --max_steps may change (earlier runs switched to bf16 mid-run)."""
    from training.loop import check_same_objective
    common = [*GIMS, "--data", str(photo_folder), "--carhynet_weights", str(random_carhynet_dir),
              "--val_every", "100", "--output", str(tmp_path / "r"), *TINY]
    assert run([*common, "--max_steps", "1"], tmp_path) == 0
    recorded = checkpoint.load(tmp_path / "r" / "last.pt", "gims")["args"]
    capsys.readouterr()
    assert run([*common, "--max_steps", "2", "--resume", "--lr", "1e-3"], tmp_path) == 2
    err = capsys.readouterr().err
    assert "--lr" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert checkpoint.load(tmp_path / "r" / "last.pt", "gims")["step"] == 1
    for flags in (["--near_miss_weight", "0.5", "--near_miss_px", "5"], ["--bn_frozen"],
                  ["--beta", "30"]):
        with pytest.raises(ValueError, match="other training settings"):
            check_same_objective(train.parse_args([*common, *flags]), recorded)
    check_same_objective(train.parse_args([*common, "--bf16", "--threads", "1"]), recorded)
    check_same_objective(train.parse_args(common), {})      # a run from before the flags
    assert run([*common, "--max_steps", "2", "--resume", "--bf16"], tmp_path) == 0
    assert checkpoint.load(tmp_path / "r" / "last.pt", "gims")["step"] == 2


def test_a_resume_takes_the_flags_it_leaves_out_from_the_run(photo_folder, random_carhynet_dir,
                                                             tmp_path, capsys):
    """`--output RUN --resume` continues RUN as started: a flag left out is the run's (its
    defaults included, here --lr and --warmup of the descriptor start), a flag given is the
    command's and checked, and the session's own flags (--bf16, --threads) stay the command's."""
    out = tmp_path / "r"
    common = [*GIMS, "--data", str(photo_folder), "--carhynet_weights", str(random_carhynet_dir),
              "--val_every", "100", "--output", str(out), *TINY]
    assert run([*common, "--max_steps", "1", "--lr", "3e-5", "--beta", "20", "--bf16",
                "--threads", "1"], tmp_path) == 0
    args = train.parse_args(["--output", str(out), "--resume", "--max_steps", "2"])
    assert (args.model, args.data, args.lr, args.beta, args.size) == (
        "gims", str(photo_folder), 3e-5, 20.0, [160, 120])
    assert (args.max_steps, args.bf16, args.threads) == (2, False, 0)
    assert train.parse_args(["--output", str(out), "--resume", "--lr", "1e-3"]).lr == 1e-3
    capsys.readouterr()
    assert run(["--output", str(out), "--resume", "--lr", "1e-3"], tmp_path) == 2
    err = capsys.readouterr().err
    assert "--lr 3e-05 -> 0.001" in err and "--beta" not in err and "--warmup" not in err
    assert run(["--output", str(out), "--resume", "--max_steps", "2"], tmp_path) == 0
    assert checkpoint.load(out / "last.pt", "gims")["step"] == 2
    # no readable last.pt: main() names it (no --data is asked for first)
    assert run(["--output", str(tmp_path / "none"), "--resume"], tmp_path) == 2
    assert "--resume: no checkpoint at" in capsys.readouterr().err


def test_perspective_reaches_the_online_pairs_and_is_checked(photo_folder, capsys):
    """--perspective P: the online matcher pairs' homographies get the TEST preset's kind of
    perspective term (row 3), 0 keeps them affine; other modes refuse it in one line."""
    from datasets.online_pairs import OnlineMatcherPairs
    from models.weights import WEIGHTS_DIR
    paths = sorted(photo_folder.glob("*.jpg"))
    rows = {}
    for perspective in (0.0, 0.0008):
        pairs = OnlineMatcherPairs(paths, WEIGHTS_DIR, size=(160, 120), perspective=perspective)
        pairs._setup()
        rows[perspective] = np.array([pairs._front_end[0][i]["H_0to1"].numpy()[2, :2]
                                      for i in range(len(paths))])
    assert np.abs(rows[0.0]).max() < 1e-12
    assert np.abs(rows[0.0008]).max() > 1e-5
    args = train.parse_args([*GIMS, "--data", str(photo_folder), "--perspective", "0.0008"])
    assert args.perspective == 0.0008
    for flags, message in ((["--perspective", "-1"], "must be >= 0"),
                           (["--pairs", "cache", "--perspective", "0.0008"], "online only"),
                           (["--model", "carhynet", "--perspective", "0.0008"], "online only")):
        assert_refused([*GIMS, "--data", str(photo_folder), *flags], message, capsys)


class _NaNTask(_GrowingTask):
    """The toy task whose batches ``bad`` (by index in the epoch) give a NaN loss."""

    def __init__(self, size: int, bad: set):
        super().__init__(size)
        self.bad = bad

    def batches(self, epoch: int, rank: int, world: int, start: int = 0):
        for i in range(start, self.size):
            yield torch.full((2, 3), float("nan") if i in self.bad else 0.1 + 0.01 * i)


def test_a_nonfinite_step_is_skipped_and_too_many_in_a_row_stop_the_run(tmp_path, capsys):
    """A NaN loss must not reach the weights: that step is skipped (and logged); ten in a row
    stop the run with a one-line reason instead of training on garbage."""
    from training.loop import MAX_NONFINITE_STEPS, NonFiniteError
    from training.loop import train as train_loop
    out = tmp_path / "run"
    out.mkdir()
    model, _ = train_loop(0, 1, "cpu", _toy_args(out, epochs=1), _NaNTask(4, {1}))
    assert torch.isfinite(model.weight).all()
    logged = [json.loads(line) for line in open(out / "log.jsonl")]
    assert [r.get("skipped_nonfinite", 0) for r in logged] == [0, 1, 0, 0]
    assert "step 2 skipped: non-finite loss or gradient" in capsys.readouterr().out
    out2 = tmp_path / "run2"
    out2.mkdir()
    with pytest.raises(NonFiniteError, match=f"{MAX_NONFINITE_STEPS} steps in a row"):
        train_loop(0, 1, "cpu", _toy_args(out2, epochs=1),
                   _NaNTask(12, set(range(1, 1 + MAX_NONFINITE_STEPS))))
    assert torch.isfinite(checkpoint.load(out2 / "last.pt", "toy")["model"]["weight"]).all()


class _ValidatedToyTask(_GrowingTask):
    """The toy task with a validation that records the weights it is given."""

    def __init__(self, size: int):
        super().__init__(size)
        self.seen = []

    def validate(self, model, device) -> dict:
        self.seen.append(model.weight.detach().clone())
        return {"score": -float(model.weight.abs().sum())}


def _toy_weights(tmp_path, steps: int, **overrides) -> torch.Tensor:
    from training.loop import train as train_loop
    out = tmp_path / f"raw{steps}"
    out.mkdir()
    train_loop(0, 1, "cpu", _toy_args(out, epochs=1, max_steps=steps, **overrides),
               _GrowingTask(3))
    return checkpoint.load(out / "last.pt", "toy")["model"]["weight"]


def test_the_weight_average_is_what_validation_scores_resumes_and_ships(tmp_path):
    """--ema 0.5: after each step the average is 0.5 * average + 0.5 * weights, from the start;
    validation sees the average, last.pt keeps both, a resumed run continues the average."""
    from training.loop import train as train_loop
    raw = [_toy_weights(tmp_path, s, lr=0.1) for s in (1, 2, 3)]
    task = _ValidatedToyTask(3)
    out = tmp_path / "ema"
    out.mkdir()
    train_loop(0, 1, "cpu", _toy_args(out, epochs=1, lr=0.1, ema=0.5, val_every=1), task)
    start = task.seen[0]
    expected = [start]
    for w in raw:
        expected.append(0.5 * expected[-1] + 0.5 * w)
    assert len(task.seen) == 4
    for got, want in zip(task.seen, expected):
        torch.testing.assert_close(got, want)
    assert not torch.allclose(expected[-1], raw[-1])         # the average is not the weights
    last = checkpoint.load(out / "last.pt", "toy")
    torch.testing.assert_close(last["model"]["weight"], raw[-1])
    torch.testing.assert_close(last["ema"]["weight"], expected[-1])
    assert last["ema_updates"] == 3
    best = checkpoint.load(out / "best.pt", "toy")
    assert best["ema"] is not None and best["validation"]["score"] == pytest.approx(
        -float(best["ema"]["weight"].abs().sum()))
    # cut after two steps, then resumed: the same average as the uninterrupted run
    cut = tmp_path / "cut"
    cut.mkdir()
    train_loop(0, 1, "cpu", _toy_args(cut, epochs=1, lr=0.1, ema=0.5, max_steps=2),
               _GrowingTask(3))
    train_loop(0, 1, "cpu", _toy_args(cut, epochs=1, lr=0.1, ema=0.5, max_steps=3, resume=True),
               _GrowingTask(3))
    resumed = checkpoint.load(cut / "last.pt", "toy")
    torch.testing.assert_close(resumed["ema"]["weight"], expected[-1])
    assert resumed["ema_updates"] == 3


def test_the_weight_average_factor_and_what_it_averages():
    from training.ema import WeightAverage
    model = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.BatchNorm1d(2))
    plain = WeightAverage(model, 0.9)
    assert plain.factor() == pytest.approx(0.9)
    ramp = WeightAverage(model, 0.9999, tau=4000)               # the reference's (yolov5's)
    assert ramp.factor() == pytest.approx(0.9999 * (1 - np.exp(-1 / 4000)))
    with torch.no_grad():
        model[0].weight.add_(1.0)
        model[1].running_mean.fill_(2.0)
        model[1].num_batches_tracked.fill_(7)
    before = plain.model[0].weight.clone()
    plain.update(model)
    torch.testing.assert_close(plain.model[0].weight, 0.9 * before + 0.1 * model[0].weight)
    torch.testing.assert_close(plain.model[1].running_mean, torch.full((2,), 0.2))
    assert int(plain.model[1].num_batches_tracked) == 7          # integers are copied
    assert not any(p.requires_grad for p in plain.model.parameters())
    with pytest.raises(ValueError, match="decay"):
        WeightAverage(model, 1.0)


@pytest.mark.parametrize("flags, message", [
    (["--ema", "1"], "--ema DECAY must be in [0, 1)"),
    (["--ema_tau", "100"], "--ema_tau must be >= 0 and needs --ema DECAY"),
])
def test_weight_average_flags_are_checked(photo_folder, flags, message, capsys):
    assert_refused([*GIMS, "--data", str(photo_folder), *flags], message, capsys)


def test_a_matcher_run_with_the_weight_average_exports_the_average(photo_folder,
                                                                   random_carhynet_dir, tmp_path):
    from models.gnn_matcher import load_gnn_matcher
    out, weights = tmp_path / "run", tmp_path / "w"
    assert run([*GIMS, "--data", str(photo_folder), "--carhynet_weights", str(random_carhynet_dir),
                "--output", str(out), "--max_steps", "2", "--val_every", "1", "--warmup", "0",
                "--lr", "1e-3", "--ema", "0.9", "--export", str(weights),
                "--export_checkpoint", "last.pt", *TINY], tmp_path) == 0
    last = checkpoint.load(out / "last.pt", "gims")
    exported = load_gnn_matcher(weights / "gims_matcher.pt")
    assert exported.meta["checkpoint_entry"] == "ema"
    name = "final_proj.weight"
    assert not torch.equal(last["ema"][name], last["model"][name])
    torch.testing.assert_close(exported.state_dict()[name], last["ema"][name].half().float())


def test_an_error_in_a_ddp_process_is_one_line_and_a_nonzero_exit(photo_folder, tmp_path, capfd):
    """The one-line errors of a single-process run also come out of `--procs 2` (or --gpus)
    runs as one line, not as the child's traceback inside spawn's."""
    code = run([*CARHYNET, "--pairs", "cache", "--data", str(photo_folder), "--output",
                str(tmp_path / "run"), "--max_steps", "2", "--procs", "2", "--accumulate", "50",
                "--pairs_per_batch", "1", *TINY], tmp_path)
    err = capfd.readouterr().err
    assert code == 2
    assert ("error: an epoch holds fewer than --accumulate 50 batches of --pairs_per_batch 1 "
            "images per process (2 processes)") in err
    assert "Traceback" not in err and "ProcessRaisedException" not in err


def test_matcher_validation_under_several_ransac_seeds(photo_folder, random_carhynet_dir,
                                                       tmp_path, monkeypatch):
    """--val_ransac_seeds 0 3: every pair is verified under both seeds; each figure is the mean
    over them, the seed-0 records are those of a single-seed validation, and a run validated
    under one seed set cannot be resumed under another."""
    from evaluation.metrics import pose_auc
    from models.gnn_matcher import GNNMatcher
    from models.matcher_init import descriptor_preserving_init_
    from models.weights import load_carhynet
    from training.loop import check_same_validation
    import matching.pipeline as pipeline
    from training.matcher_validation import MatcherValidation
    common = dict(count=2, max_keypoints=96, cache_root=tmp_path / "cache", heldout=1, val=2,
                  thresholds=(0.02,))
    carhynet = load_carhynet(random_carhynet_dir)
    net = descriptor_preserving_init_(GNNMatcher())
    single = MatcherValidation(photo_folder, carhynet, "fp", **common)(net)
    seeds_seen = []
    verify = pipeline.Matcher.verify

    def spy(self, *a, **kw):
        seeds_seen.append(self.opts.ransac_seed)
        return verify(self, *a, **kw)

    monkeypatch.setattr(pipeline.Matcher, "verify", spy)
    both = MatcherValidation(photo_folder, carhynet, "fp", ransac_seeds=(0, 3), **common)(net)
    assert seeds_seen == [0, 3, 0, 3]                           # two pairs, both seeds each
    rows = both["per_pair"]["t0.02"]
    assert both["per_pair"]["ransac_seeds"] == [0, 3]
    assert rows["corner_error"] == single["per_pair"]["t0.02"]["corner_error"]
    assert rows["corner_error_by_seed"][0] == rows["corner_error"]
    per_seed = [pose_auc(np.array([np.inf if e is None else e for e in errs]), (5,))[0]
                for errs in rows["corner_error_by_seed"]]
    assert both["by_threshold"]["t0.02"]["auc5"] == pytest.approx(np.mean(per_seed))
    args = train.parse_args([*GIMS, "--data", str(photo_folder), "--val_ransac_seeds", "0", "3"])
    with pytest.raises(ValueError, match="val_ransac_seeds"):
        check_same_validation(args, {})                  # a run from before the flag: seed 0
    check_same_validation(args, {"val_ransac_seeds": ["0", "3"]})


def test_paths_that_cannot_work_stop_before_any_file_is_written(photo_folder, tmp_path, capsys):
    """A file where a folder goes, a missing CAR-HyNet, a binary --data, an empty --use_cache
    and a broken last.pt: one line each, exit 2, and no run folder or args.json left behind
    (or, for --resume, the run's own args.json untouched)."""
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    for flag in ("--output", "--cache", "--export"):
        assert_refused([*CARHYNET, "--data", str(photo_folder), flag, str(a_file)],
                       f"{flag} {a_file} is a file, not a folder", capsys)
    out = tmp_path / "run"
    cases = [
        ([*GIMS, "--data", str(photo_folder), "--carhynet_weights", str(tmp_path / "none")],
         "car_hynet.pt not found"),
        ([*CARHYNET, "--data", str(photo_folder / "img0.jpg")],
         "is not a text file of image paths"),
        ([*CARHYNET, "--data", str(photo_folder), "--use_cache", str(tmp_path), str(tmp_path)],
         "no settings.json, so not a cache folder"),
    ]
    for argv, message in cases:
        assert run([*argv, *TINY, "--output", str(out), "--max_steps", "1"], tmp_path) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and "Traceback" not in err, err
        assert not out.exists()
    out.mkdir()
    (out / "args.json").write_text("the run's own")
    (out / "last.pt").write_bytes(b"not a checkpoint")
    assert run([*CARHYNET, "--data", str(photo_folder), *TINY, "--output", str(out),
                "--resume"], tmp_path) == 2
    assert "is unreadable" in capsys.readouterr().err
    assert (out / "args.json").read_text() == "the run's own"


def test_a_second_run_on_a_busy_run_folder_is_refused(photo_folder, tmp_path, capsys):
    """While one train.py holds RUN (here: this process, through the lock), another on the
    same --output is refused before it reads or writes anything there, --resume and
    --overwrite alike; the lock dies with its holder, and a refused run leaves no folder."""
    import subprocess
    import sys
    from training.run_lock import RunFolderBusy, run_folder_lock
    out = tmp_path / "run"
    with run_folder_lock(out):
        for extra in ([], ["--resume"], ["--overwrite"]):
            assert run([*CARHYNET, "--data", str(photo_folder), *TINY, "--output", str(out),
                        "--max_steps", "1", *extra], tmp_path) == 2
            err = capsys.readouterr().err
            assert err == (f"error: --output {out}: another train.py is running there (pid "
                           f"{os.getpid()}); wait for it to end, or pick another --output\n")
        code = (f"from training.run_lock import run_folder_lock\n"
                f"with run_folder_lock({str(out)!r}): pass")
        other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                               cwd=Path(train.__file__).parent)
        assert other.returncode == 1 and "RunFolderBusy" in other.stderr
    assert not out.exists()                  # made by the lock, left with nothing in it
    with pytest.raises(RunFolderBusy):       # held in this process: flock is per open file
        with run_folder_lock(out), run_folder_lock(out):
            pass
    (tmp_path / "a_file").write_text("x")       # a folder that cannot be made: one line
    with pytest.raises(OSError, match="a_file/run: cannot write there"):
        with run_folder_lock(tmp_path / "a_file" / "run"):
            pass


def test_the_model_defaults_to_the_matcher_as_the_briefs_multi_gpu_command_runs_it(capsys):
    """``python train.py --data DIR --gpus 0,1,2,3`` trains the GIMS matcher on the shipped
    CAR-HyNet, with the matcher's defaults (its start's learning rate, run folder runs/gims)."""
    args = train.parse_args(["--data", "x"])
    assert args.model == "gims" and args.output == "runs/gims" and args.carhynet_weights == "weights"
    assert args.lr == train.parse_args(["--model", "gims", "--data", "x"]).lr
    assert_refused(["--gpus", "0,1,2,3"], "--data is required", capsys)


def test_a_resume_on_another_number_of_processes_says_it_is_no_longer_exact():
    assert train.world_change_note({"gpus": None, "procs": 1}, 1) is None
    assert train.world_change_note({"gpus": "0,1,2,3", "procs": 1}, 4) is None
    note = train.world_change_note({"gpus": "0,1", "procs": 1}, 1)
    assert note.startswith("note: the run trained on 2 process(es), this resume on 1")
    assert "trained on 2" in train.world_change_note({"procs": 2}, 1)


def test_an_export_of_a_run_that_never_validates_is_refused_before_training(capsys):
    assert_refused(["--data", "x", "--val_every", "0", "--export", "w"],
                   "--val_every 0 writes no best.pt", capsys)
    args = train.parse_args(["--data", "x", "--val_every", "0", "--export", "w",
                             "--export_checkpoint", "last.pt"])
    assert args.export_checkpoint == "last.pt"


# --- the images a run splits, and the caches it is given ----------------------------------------
def _copy_photos(photo_folder, folder):
    import shutil
    shutil.copytree(photo_folder, folder)
    return folder


def test_a_list_file_trains_the_matcher_and_a_resume_on_other_images_is_refused(
        photo_folder, random_carhynet_dir, tmp_path, capsys):
    """--data LIST stopped at the matcher's step-0 validation ('give --data_root as the image
    folder'); a resume after the listing changed reshuffled every part of the split, so a
    held-out image was trained on, without a word."""
    listing = tmp_path / "photos.txt"
    names = sorted(p.name for p in photo_folder.iterdir())
    listing.write_text("".join(f"{photo_folder / n}\n" for n in names[:-1]))
    common = [*GIMS, "--data", str(listing), "--carhynet_weights", str(random_carhynet_dir),
              "--val_every", "100", *TINY, "--output", str(tmp_path / "run")]
    assert run([*common, "--max_steps", "1"], tmp_path) == 0
    listing.write_text(listing.read_text() + f"{photo_folder / names[-1]}\n")
    assert run([*common, "--max_steps", "2", "--resume"], tmp_path) == 2
    err = capsys.readouterr().err
    assert "--resume: the images of --data" in err and "the split would differ" in err
    assert checkpoint.load(tmp_path / "run" / "last.pt", "gims")["step"] == 1


def test_a_validation_image_that_does_not_decode_is_refused_before_the_caches(
        photo_folder, tmp_path, capsys):
    """A cut-off JPEG passes the header check: validation stopped on it after the cache build."""
    from datasets.split import split_images
    from datasets.images import list_images
    folder = _copy_photos(photo_folder, tmp_path / "photos")
    val = split_images(list_images(folder).paths, 1, 1, 0)["val"][0]
    val.write_bytes(val.read_bytes()[:2000])
    assert run([*CARHYNET, "--data", str(folder), *TINY, "--output", str(tmp_path / "run"),
                "--max_steps", "1"], tmp_path) == 2
    assert f"1 validation image(s) of --data do not decode (first: {val})" in \
        capsys.readouterr().err
    assert not (tmp_path / "cache").exists()


def test_a_used_cache_of_other_settings_or_of_held_out_images_is_refused(photo_folder, tmp_path):
    """It was trained on as it was: 96 keypoints at 160x120 under a 400-keypoint run."""
    import argparse
    from datasets.errors import DatasetError
    from datasets.pair_cache import write_settings
    from datasets.split import split_images
    from datasets.images import list_images
    split = split_images(list_images(photo_folder).paths, 1, 1, 0)
    cache = tmp_path / "grown"
    args = argparse.Namespace(use_cache=[str(cache), str(cache)], size=[160, 120],
                              max_keypoints=96, data=str(photo_folder), heldout=1, val=1,
                              split_seed=0)
    with pytest.raises(DatasetError, match="no settings.json"):
        train.check_used_cache(args)
    write_settings(cache, split["train"], 0, (160, 120), 96, True)
    train.check_used_cache(args)                                       # the run's own
    for key, value, says in (("max_keypoints", 400, "--max_keypoints 96"),
                             ("size", [640, 480], "--size 160 120")):
        with pytest.raises(DatasetError, match=f"its pairs were made with {says}"):
            train.check_used_cache(argparse.Namespace(**{**vars(args), key: value}))
    write_settings(cache, split["train"] + split["val"], 0, (160, 120), 96, True)
    with pytest.raises(DatasetError, match="1 of its images are held out or validation images"):
        train.check_used_cache(args)


def test_a_used_cache_whose_image_was_overwritten_is_refused(photo_folder, tmp_path):
    """train.py --use_cache reads the pairs as they are: a pair of an image replaced in place
    would train on the old picture."""
    import argparse
    import shutil
    from datasets.errors import DatasetError
    from datasets.pair_cache import write_settings
    images = tmp_path / "images"
    shutil.copytree(photo_folder, images)
    paths = sorted(p for p in images.iterdir() if p.suffix in (".jpg", ".png"))[:2]
    cache = tmp_path / "grown"
    write_settings(cache, paths, 0, (160, 120), 96, True)
    (cache / "000001.npz").write_bytes(b"a pair")              # only present pairs count
    args = argparse.Namespace(use_cache=[str(cache)], size=[160, 120], max_keypoints=96,
                              data=None)
    train.check_used_cache(args)
    paths[0].write_bytes(paths[0].read_bytes() + b"\0")        # its pair is not in the cache
    train.check_used_cache(args)
    paths[1].write_bytes(paths[1].read_bytes() + b"\0")
    with pytest.raises(DatasetError, match=f"1 of its images changed since their pairs were "
                                           f"made \\(first: {paths[1]}\\)"):
        train.check_used_cache(args)


@pytest.mark.skipif(not __import__("sys").platform.startswith("linux"), reason="reads /proc")
def test_a_sigterm_to_a_ddp_launcher_stops_every_process_after_one_step_and_saves_it(
        photo_folder, random_carhynet_dir, tmp_path):
    """kill PID reached the launcher alone: its processes trained on, and it said 'interrupted
    before the run saved a step' at once. A terminal's Ctrl-C stopped them without a save."""
    import signal
    import subprocess
    import sys
    import time
    from processes import children, running
    out = tmp_path / "run"
    cmd = [sys.executable, "train.py", *GIMS, "--data", str(photo_folder), "--carhynet_weights",
           str(random_carhynet_dir), *TINY, "--val_every", "1000", "--save_every", "1000",
           "--max_steps", "500", "--procs", "2", "--threads", "1", "--output", str(out),
           "--cache", str(tmp_path / "cache")]
    proc = subprocess.Popen(cmd, cwd=train.__file__.rsplit("/", 1)[0], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    log = out / "log.jsonl"
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline and not (
            log.is_file() and sum('"loss"' in line for line in log.read_text().splitlines()) >= 2):
        time.sleep(0.1)
    ranks = children(proc.pid)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("interrupted: step ") and last.endswith(
        f"is saved in {out / 'last.pt'}; continue with --resume"), err
    saved = checkpoint.load(out / "last.pt", "gims")["step"]
    assert f"step {saved} is saved" in last and 2 <= saved < 500
    assert "Traceback" not in err and err.count("interrupt: the run stops after this step") == 1
    assert not any(map(running, ranks))


def _ddp_command(photo_folder, random_carhynet_dir, tmp_path, steps: int) -> list[str]:
    import sys
    return [sys.executable, "train.py", *GIMS, "--data", str(photo_folder), "--carhynet_weights",
            str(random_carhynet_dir), *TINY, "--val_every", "1000", "--max_steps", str(steps),
            "--procs", "2", "--threads", "1", "--output", str(tmp_path / "run"), "--cache",
            str(tmp_path / "cache")]


def test_a_ddp_port_in_use_or_a_process_killed_outright_is_one_line(
        photo_folder, random_carhynet_dir, tmp_path):
    """Both gave torch's tracebacks (40 lines for the port, 20 for the kill), exit 1."""
    import os
    import signal
    import socket
    import subprocess
    import time
    from processes import children
    cwd = train.__file__.rsplit("/", 1)[0]
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        env = dict(os.environ, MASTER_PORT=str(taken.getsockname()[1]))
        proc = subprocess.run(_ddp_command(photo_folder, random_carhynet_dir, tmp_path, 2),
                              cwd=cwd, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith(
        "error: process 0 could not join the process group at 127.0.0.1:")
    proc = subprocess.Popen(_ddp_command(photo_folder, random_carhynet_dir, tmp_path / "k", 500),
                            cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while len(children(proc.pid)) < 2 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(3)                                 # the processes are in their group by now
    rank = max(children(proc.pid) - {p for p in children(proc.pid)
                                     if "resource_tracker" in open(f"/proc/{p}/cmdline").read()})
    os.kill(rank, signal.SIGKILL)                 # as the OOM killer does
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2 and "Traceback" not in err, err
    assert "was killed by SIGKILL (out of memory?); the others were stopped" in err


def test_a_resume_on_more_processes_continues_the_epoch_where_it_stood(
        photo_folder, random_carhynet_dir, tmp_path):
    """The position counts each process's batches: 2 of 5 on one process read as 2 of 2 on
    two, which skipped to the next epoch (and 2 -> 1 trained half an epoch again)."""
    common = [*GIMS, "--data", str(photo_folder), "--carhynet_weights", str(random_carhynet_dir),
              "--val_every", "100", *TINY, "--output", str(tmp_path / "run")]
    assert run([*common, "--max_steps", "2"], tmp_path) == 0          # 5 training images
    ckpt = checkpoint.load(tmp_path / "run" / "last.pt", "gims")
    assert (ckpt["epoch"], ckpt["batch_in_epoch"]) == (0, 2)
    assert run([*common, "--max_steps", "3", "--resume", "--procs", "2", "--threads", "1"],
               tmp_path) == 0
    ckpt = checkpoint.load(tmp_path / "run" / "last.pt", "gims")
    assert (ckpt["step"], ckpt["epoch"], ckpt["batch_in_epoch"]) == (3, 0, 2)


def test_a_log_cut_mid_record_is_mended_when_the_run_goes_on(tmp_path):
    """A run killed (or out of disk) in the middle of a log record: the resumed run's first
    record was glued onto the cut line, and every later read of log.jsonl failed on it."""
    from training.loop import Logger
    log = tmp_path / "log.jsonl"
    log.write_text('{"step": 1, "loss": 2.0}\n{"step": 2, "lo')
    Logger(log, enabled=True).write(step=3, loss=1.0)
    assert [json.loads(line)["step"] for line in log.read_text().splitlines()] == [1, 3]
    Logger(log, enabled=True).write(step=4, loss=0.5)        # a whole log is left as it is
    assert [json.loads(line)["step"] for line in log.read_text().splitlines()] == [1, 3, 4]
    Logger(tmp_path / "new.jsonl", enabled=True)               # none yet: nothing to mend
    assert not (tmp_path / "new.jsonl").exists()


@pytest.mark.parametrize("flag", ["--export", "--output"])
def test_a_run_folder_or_export_nothing_can_be_written_in_is_refused_at_once(flag, capsys):
    """/proc takes no new file, for root too: --export failed after the whole training,
    --output after the data preparation."""
    assert_refused(["--data", "x", flag, "/proc/gims_test"], "cannot write in /proc", capsys)


def test_a_run_records_the_code_it_ran(photo_folder, tmp_path, monkeypatch):
    """Every checkpoint (and so the exported weights' run_args) says which commit trained it,
    and whether the checkout had uncommitted changes; outside a git checkout it says so."""
    import subprocess
    from training import provenance
    out = tmp_path / "run"
    assert run([*CARHYNET, "--pairs", "cache", "--data", str(photo_folder), *TINY, "--output",
                str(out), "--max_steps", "1", "--val_every", "100"], tmp_path) == 0
    recorded = checkpoint.load(out / "last.pt", "carhynet")["args"]["code_version"]
    assert recorded == provenance.code_version_text()
    if (provenance.ROOT / ".git").exists():      # a checkout (CI clones one)
        head = subprocess.run(["git", "-C", str(provenance.ROOT), "rev-parse", "HEAD"],
                              capture_output=True, text=True).stdout.strip()
        assert recorded in (head, head + "+modified") and len(head) == 40
    monkeypatch.setattr(provenance, "ROOT", tmp_path)          # no git checkout there
    assert provenance.code_version()["commit"] is None
    assert provenance.code_version_text().startswith("unknown (not a git checkout")

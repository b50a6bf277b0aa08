"""train.py: tiny end-to-end runs, resume, 2-process CPU DDP, and bad input."""
import json

import cv2
import numpy as np
import pytest
import torch

import train
from models.carhynet import CARHyNet
from models.hynet_loss import hynet_loss
from training import checkpoint
from training.distributed import DeviceError, launch, parse_devices

TINY = ["--size", "160", "120", "--max_keypoints", "96", "--heldout", "1", "--val", "1",
        "--val_pairs", "1", "--cache_workers", "1", "--log_every", "1", "--save_every", "1"]
CARHYNET = ["--model", "carhynet", "--batch_size", "16", "--pairs_per_batch", "2"]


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


def test_carhynet_then_gims_train_on_a_tiny_folder_and_resume(photo_folder, tmp_path):
    out, weights = tmp_path / "run_c", tmp_path / "weights"
    assert run([*CARHYNET, "--data", str(photo_folder), "--output", str(out), "--max_steps", "2",
                "--val_every", "2", "--export", str(weights), *TINY], tmp_path) == 0
    assert (weights / "car_hynet.pt").is_file()
    steps = [json.loads(line).get("step") for line in open(out / "log.jsonl")]
    assert 2 in steps
    # --resume continues the step count from last.pt
    assert run([*CARHYNET, "--data", str(photo_folder), "--output", str(out), "--max_steps", "3",
                "--val_every", "10", "--resume", *TINY], tmp_path) == 0
    ckpt = checkpoint.load(out / "last.pt", "carhynet")
    assert ckpt["step"] == 3
    # the matcher trains on the same cache with the exported CAR-HyNet
    out_g = tmp_path / "run_g"
    assert run(["--model", "gims", "--data", str(photo_folder), "--output", str(out_g),
                "--max_steps", "2", "--val_every", "2", "--carhynet_weights", str(weights),
                "--export", str(weights), *TINY], tmp_path) == 0
    assert (weights / "gims_matcher.pt").is_file()
    val = [json.loads(line)["validation"] for line in open(out_g / "log.jsonl") if "validation" in line]
    assert {"auc5", "auc10", "auc25", "precision", "recall"} <= set(val[-1])
    # --init fine-tunes from a shipped weight file: step 0 starts from those weights
    out_i = tmp_path / "run_init"
    assert run(["--model", "gims", "--data", str(photo_folder), "--output", str(out_i),
                "--max_steps", "1", "--val_every", "5", "--carhynet_weights", str(weights),
                "--init", str(weights / "gims_matcher.pt"), "--lr", "0", *TINY], tmp_path) == 0
    shipped = torch.load(weights / "gims_matcher.pt", weights_only=True)["model"]
    tuned = checkpoint.load(out_i / "last.pt", "gims")["model"]
    for k, v in shipped.items():
        if k.endswith("weight") and v.is_floating_point():
            torch.testing.assert_close(tuned[k], v.float())   # lr 0: nothing moved


def _train_and_save(rank, world, device, args):
    from training.loop import train as train_loop
    from training.tasks import TASKS
    task = TASKS[args.model](args, args.train_dir, args.val_dir)
    model, _ = train_loop(rank, world, device, args, task)
    torch.save(model.state_dict(), f"{args.output}/replica{rank}.pt")


def test_two_process_cpu_ddp_keeps_replicas_identical(photo_folder, tmp_path):
    args = train.parse_args([*CARHYNET, "--data", str(photo_folder), "--output", str(tmp_path),
                             "--max_steps", "2", "--val_every", "10", "--procs", "2",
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


def test_unreadable_images_are_skipped_with_a_count(photo_folder, tmp_path, capsys):
    folder = tmp_path / "mixed"
    folder.mkdir()
    for p in sorted(photo_folder.glob("*.jpg")):
        (folder / p.name).write_bytes(p.read_bytes())
    (folder / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    args = train.parse_args([*CARHYNET, "--data", str(folder), "--cache", str(tmp_path / "c"), *TINY])
    train.prepare_data(args)
    assert "skipped 1 unreadable" in capsys.readouterr().out

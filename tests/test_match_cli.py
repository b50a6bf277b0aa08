"""match.py end to end, and every kind of bad input it must survive."""
import json
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest

import match
from common.atomic_files import save_npz
from matching.pipeline import MatchOptions

KEYS = {"keypoints0", "keypoints1", "matches", "match_confidence", "homography", "inliers"}


def run_cli(*args):
    return match.main([str(a) for a in args])


@pytest.fixture
def pair_files(tmp_path, warped_pair):
    img0, img1, H = warped_pair
    p0, p1 = tmp_path / "a.png", tmp_path / "b.png"
    cv2.imwrite(str(p0), img0)
    cv2.imwrite(str(p1), img1)
    return p0, p1, H


def test_ssn_end_to_end_writes_npz_and_picture(tmp_path, pair_files):
    p0, p1, H = pair_files
    out, viz = tmp_path / "out.npz", tmp_path / "out.png"
    assert run_cli("--image0", p0, "--image1", p1, "--method", "ssn", "--output", out,
                   "--viz", viz, "--max_keypoints", 2000) == 0
    z = np.load(out)
    assert KEYS <= set(z.files)
    n, m = len(z["keypoints0"]), len(z["keypoints1"])
    assert z["keypoints0"].shape == (n, 2) and z["matches"].shape == (n,)
    assert z["matches"].max() < m and z["inliers"].shape == (n,)
    assert z["inliers"].sum() > 200
    # the estimated homography agrees with the true one on the image corners
    corners = np.array([[0, 0, 1], [511, 0, 1], [511, 511, 1], [0, 511, 1]], float)
    est, ref = corners @ z["homography"].T, corners @ H.T
    err = np.linalg.norm(est[:, :2] / est[:, 2:] - ref[:, :2] / ref[:, 2:], axis=1)
    assert err.mean() < 3.0
    assert cv2.imread(str(viz)) is not None
    by_confidence = tmp_path / "confidence.png"
    assert run_cli("--image0", p0, "--image1", p1, "--method", "ssn", "--viz", by_confidence,
                   "--viz_by", "confidence", "--max_keypoints", 2000) == 0
    assert cv2.imread(str(by_confidence)).shape == cv2.imread(str(viz)).shape
    warped = tmp_path / "warped.png"
    assert run_cli("--image0", p0, "--image1", p1, "--method", "ssn", "--warp_viz", warped,
                   "--max_keypoints", 2000) == 0
    assert cv2.imread(str(warped)).shape == cv2.imread(str(p1)).shape


def test_scn_with_explicit_random_carhynet(tmp_path, pair_files, random_carhynet_dir):
    p0, p1, _ = pair_files
    out = tmp_path / "scn.npz"
    assert run_cli("--image0", p0, "--image1", p1, "--method", "scn", "--output", out,
                   "--weights", random_carhynet_dir, "--max_keypoints", 500) == 0
    z = np.load(out)
    assert KEYS <= set(z.files) and len(z["keypoints0"]) == 500


def test_resize_reports_input_pixel_coordinates(tmp_path, pair_files):
    p0, p1, _ = pair_files
    out = tmp_path / "r.npz"
    assert run_cli("--image0", p0, "--image1", p1, "--method", "ssn", "--resize", 256, 256,
                   "--output", out) == 0
    k = np.load(out)["keypoints0"]
    assert k[:, 0].max() > 300            # detected at 256 px, reported in the 512 px input


def test_threads_sets_the_threads_of_torch_and_opencv(tmp_path, pair_files):
    """Several matches at once on the same cores run faster on one thread each (match.py's
    use_threads); the count must reach both libraries, and 0 must leave them as they were."""
    import torch
    p0, p1, _ = pair_files
    before = torch.get_num_threads(), cv2.getNumThreads()
    try:
        torch.set_num_threads(2)            # not 1, so that a count that never arrives shows
        cv2.setNumThreads(2)
        assert run_cli("--image0", p0, "--image1", p1, "--method", "ssn", "--threads", 0) == 0
        assert (torch.get_num_threads(), cv2.getNumThreads()) == (2, 2)
        assert run_cli("--image0", p0, "--image1", p1, "--method", "ssn", "--threads", 1) == 0
        assert (torch.get_num_threads(), cv2.getNumThreads()) == (1, 1)
    finally:
        torch.set_num_threads(before[0])
        cv2.setNumThreads(before[1])


def test_missing_weights_is_a_clear_error(tmp_path, pair_files, capsys):
    p0, p1, _ = pair_files
    out = tmp_path / "g.npz"
    assert run_cli("--image0", p0, "--image1", p1, "--method", "gims", "--weights", tmp_path,
                   "--output", out) == 2
    err = capsys.readouterr().err
    assert "weight file" in err and "not found" in err and err.count("\n") == 1
    assert not out.exists()


@pytest.mark.parametrize("kind", ["grey", "rgba", "16bit"])
def test_grey_rgba_and_16bit_images_are_accepted(tmp_path, photo_bgr, kind):
    img = photo_bgr
    if kind == "grey":
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    elif kind == "rgba":
        img = cv2.cvtColor(img, cv2.COLOR_BGR2BGRA)
    else:
        img = img.astype(np.uint16) * 257
    path = tmp_path / f"{kind}.png"
    cv2.imwrite(str(path), img)
    out = tmp_path / f"{kind}.npz"
    assert run_cli("--image0", path, "--image1", path, "--method", "ssn", "--output", out,
                   "--max_keypoints", 300) == 0
    assert (np.load(out)["matches"] >= 0).sum() > 100


@pytest.mark.parametrize("case, message", [
    ("missing", "image not found"),
    ("not_image", "cannot decode"),
    ("empty_file", "cannot decode"),
    ("tiny", "at least 64 px"),
])
def test_unusable_files_give_one_line_errors(tmp_path, pair_files, capsys, case, message):
    p0, _, _ = pair_files
    bad = tmp_path / f"{case}.png"
    if case == "not_image":
        bad.write_text("this is not a picture")
    elif case == "empty_file":
        bad.write_bytes(b"")
    elif case == "tiny":
        cv2.imwrite(str(bad), np.full((40, 80, 3), 128, np.uint8))
    out = tmp_path / "o.npz"
    assert run_cli("--image0", p0, "--image1", bad, "--method", "ssn", "--output", out) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and "Traceback" not in err
    assert not out.exists()


def test_two_positional_images_are_image0_and_image1(tmp_path, pair_files):
    p0, p1, _ = pair_files
    args = match.parse_args([str(p0), str(p1)])
    assert (args.image0, args.image1) == (str(p0), str(p1))
    out = tmp_path / "positional.npz"
    assert run_cli(p0, p1, "--method", "ssn", "--output", out, "--max_keypoints", 500) == 0
    assert (np.load(out)["matches"] >= 0).sum() > 50


def test_a_truncated_png_is_one_line_without_opencvs_warning(tmp_path, pair_files, capfd):
    p0, _, _ = pair_files
    bad = tmp_path / "truncated.png"
    bad.write_bytes(p0.read_bytes()[:40])   # a PNG signature and header, then nothing
    assert run_cli(p0, bad, "--method", "ssn") == 2
    err = capfd.readouterr().err.strip()
    assert err == f"error: cannot decode {bad} as an image"


def test_blank_image_gives_a_valid_empty_result(tmp_path, pair_files):
    p0, _, _ = pair_files
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((200, 300, 3), 90, np.uint8))
    out = tmp_path / "blank.npz"
    for method_args in (["--method", "ssn"],):
        assert run_cli("--image0", blank, "--image1", p0, *method_args, "--output", out) == 0
        z = np.load(out)
        assert z["keypoints0"].shape == (0, 2) and z["matches"].shape == (0,)
        assert np.isnan(z["homography"]).all()


def test_the_summary_says_when_there_is_no_homography_or_a_doubtful_one():
    """Unrelated photographs give RANSAC a handful of chance inliers and an H all the same, and
    inliers along one line fix H along that line only: the summary says so, so that nobody
    trusts its --warp_viz picture."""
    from matching.pipeline import MatchResult
    rng = np.random.default_rng(0)
    k0 = rng.uniform(0, 500, (50, 2))
    matches = np.where(np.arange(50) < 30, np.arange(50), -1)
    inliers = np.arange(50) < 7
    result = MatchResult("ssn", k0, k0.copy(), matches, np.ones(50), np.eye(3), inliers)
    assert "from only 7 inliers, likely wrong" in "\n".join(match.summary(result))
    result.inliers = np.arange(50) < match.FEW_INLIERS
    assert "homography:" not in "\n".join(match.summary(result))
    # the same inliers squeezed into a band 1 px wide and 500 px long, in image 1 only
    k1 = k0.copy()
    k1[:, 1] = 200 + rng.uniform(0, 1, 50)
    result.keypoints1 = k1
    assert "inliers lie near one line" in "\n".join(match.summary(result))
    result.H = None
    assert "homography: none" in "\n".join(match.summary(result))


def test_inlier_spread_is_a_band_s_width_over_its_length():
    from matching.ransac import inlier_spread
    t = np.linspace(0, 100, 21)
    line = np.stack([t, 2 * t], 1)
    square = np.stack(np.meshgrid(t, t), -1).reshape(-1, 2)
    assert inlier_spread(line, line) == pytest.approx(0, abs=1e-12)
    assert inlier_spread(square, square) == pytest.approx(1)
    band = np.stack([t, np.tile([0.0, 10.0], 11)[:21]], 1)   # 100 px long, 10 px wide
    # spread across (std 5) over spread along (std 30.3): the thinner image decides
    assert inlier_spread(band, square) == pytest.approx(5 / t.std(), rel=0.02)
    assert np.isnan(inlier_spread(line[:3], line[:3]))
    assert inlier_spread(np.ones((5, 2)), square) == 0


def test_single_keypoint_gives_a_valid_result(tmp_path, pair_files, random_carhynet_dir):
    p0, p1, _ = pair_files
    for method in ("ssn", "scn"):
        out = tmp_path / f"one_{method}.npz"
        assert run_cli("--image0", p0, "--image1", p1, "--method", method, "--max_keypoints", 1,
                       "--weights", random_carhynet_dir, "--output", out) == 0
        z = np.load(out)
        assert z["keypoints0"].shape == (1, 2)
        assert (z["matches"] >= 0).sum() == 0   # a ratio test needs two candidates


@pytest.mark.parametrize("flags, says, max_side", [
    ([], "is 2400x1800: matched at 1600x1200", 1600),
    (["--max_side", 2000], "is 2400x1800: matched at 2000x1500", 2000),
    (["--max_side", 0], None, 0),              # a way to keep the full size
    (["--resize", 800], None, 1600)])          # the longer side, as SuperGlue's --resize 800
def test_very_large_image_is_downscaled_with_a_notice(tmp_path, photo_bgr, capsys, flags, says,
                                                      max_side):
    """The 1600 px cap had no flag: a user could not match a large photograph at full size."""
    big = cv2.resize(photo_bgr, (2400, 1800), interpolation=cv2.INTER_LINEAR)
    path = tmp_path / "big.jpg"
    cv2.imwrite(str(path), big)
    out = tmp_path / "big.npz"
    assert run_cli("--image0", path, "--image1", path, "--method", "ssn", "--output", out,
                   "--max_keypoints", 1000, *flags) == 0
    printed = capsys.readouterr().out
    assert (says in printed) if says else ("matched at" not in printed)
    saved = np.load(out)
    assert saved["keypoints0"][:, 0].max() > 1700          # in the input's pixels
    assert json.loads(str(saved["settings"]))["max_side"] == max_side


def test_the_working_size_of_each_resize_and_cap():
    from matching.pipeline import _working_image
    image = np.zeros((600, 800, 3), np.uint8)
    for opts, size in ((MatchOptions(resize=640), (640, 480)),      # down to the longer side
                       (MatchOptions(resize=1600), (1600, 1200)),   # and up
                       (MatchOptions(resize=(320, 320)), (320, 320)),
                       (MatchOptions(resize=800), (800, 600)),      # already that size
                       (MatchOptions(max_side=400), (400, 300)),
                       (MatchOptions(max_side=0), (800, 600))):
        notices = []
        work, scale = _working_image(image, opts, notices, "a.png")
        assert work.shape[1::-1] == size
        assert scale == pytest.approx((800 / size[0], 600 / size[1]))
        assert bool(notices) == (opts.max_side == 400)
    strip = np.zeros((100, 2000, 3), np.uint8)          # the short side stays >= 64 px
    assert _working_image(strip, MatchOptions(resize=640), [], "s")[0].shape[:2] == (64, 1280)


@pytest.mark.parametrize("args", [
    ["--image0", "a.png"],                                  # second image missing
    ["--method", "nope"],
    ["--max_keypoints", "lots"],
    ["--output", "out.txt"],
    ["--viz", "matches.xyz"],                               # no encoder for it
    ["--graph_viz", "graph"],
    ["--size_dustbin", "20"],                               # SLOPE and FROM
    ["--viz_by", "rainbow"],
    ["--warp_viz", "fused.pdf"],                            # OpenCV cannot write it
    ["--pairs", "p.txt", "--output_dir", "o", "--warp_viz", "w.png"],
    ["a.png"],                                              # one positional image
    ["a.png", "b.png", "c.png"],
    ["a.png", "b.png", "--image0", "c.png"],                # both ways at once
    ["a.png", "b.png", "--pairs", "p.txt", "--output_dir", "o"],
    ["--resize", "640", "480", "360"],
    ["--resize", "32"],
    ["--resize", "640", "--max_side", "800"],            # which one sizes the input?
    ["--max_side", "10"],
    ["--max_side", "-1"],
])
def test_bad_flags_exit_with_usage_error(args):
    with pytest.raises(SystemExit) as exc:
        match.parse_args(args)
    assert exc.value.code == 2


def test_bad_flag_values_are_one_line_errors(tmp_path, pair_files, capsys):
    p0, p1, _ = pair_files
    for flag, value in (("--resize", [10, 10]), ("--resize", [100000]), ("--max_keypoints", [-3]),
                        ("--size_dustbin", [-1, 8]), ("--threads", [-1]), ("--threads", [100000]),
                        ("--match_threshold", [1])):  # no probability reaches 1: no match ever
        with pytest.raises(SystemExit) as exc:        # refused by the parser, naming the flag
            run_cli("--image0", p0, "--image1", p1, "--method", "ssn", flag, *value)
        assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("error: --") == 7 and "Traceback" not in err
    assert "--resize: each value must be in [64, 8192], got 10" in err
    assert "--resize: each value must be in [64, 8192], got 100000" in err   # a 22.5 GB image
    assert "--max_keypoints must be >= 0, got -3" in err
    assert "--match_threshold must be in [0, 1), got 1" in err
    assert "--threads must be in [0, " in err and "got 100000" in err   # a machine's process limit
    with pytest.raises(SystemExit):                   # an output path that is a folder
        match.parse_args(["--image0", str(p0), "--image1", str(p1), "--output", str(tmp_path)])



@pytest.mark.parametrize("device, says", [
    ("bogus", "not a device name (cpu, cuda or cuda:N)"),
    ("", "not a device name"),
    ("mps", "runs on cpu or cuda only"),             # torch knows it, this project does not
])
def test_a_device_this_project_cannot_use_is_refused_before_any_work(device, says, capsys):
    with pytest.raises(SystemExit) as exc:
        match.parse_args(["--device", device])          # the demo: nothing read or matched
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0], err


def test_device_error_names_the_cuda_devices_there_are(monkeypatch):
    import torch

    from matching.cli import device_error
    assert device_error("device", "cpu") is None and device_error("device", "cpu:0") is None
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert "sees no CUDA device" in device_error("device", "cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert device_error("gpu", "cuda:1") is None
    assert device_error("gpu", "cuda:2") == "--gpu cuda:2: this machine has 2 CUDA device(s)"
    with pytest.raises(ValueError, match="this machine has 2"):   # the Python API says the same
        MatchOptions(method="ssn", device="cuda:3").validate()


@pytest.mark.parametrize("setting, says", [
    (dict(beta=float("nan")), "beta must be > 0 and finite, got nan"),
    (dict(alpha=101.0), "alpha must be in [0, 100]"),
    (dict(theta=-1), "theta must be >= 0"),
    (dict(theta=2.5), "theta must be a whole number of vertices, got 2.5"),
])
def test_agc_settings_out_of_range_are_refused_by_the_matcher(setting, says):
    """The same AGC_RANGES as the scripts' --beta/--alpha/--theta; NaN fails every test."""
    with pytest.raises(ValueError, match=re.escape(says)):
        MatchOptions(method="gims", **setting).validate()


@pytest.mark.parametrize("setting, says", [
    (dict(max_keypoints="1024"), "max_keypoints must be an integer >= 0 (0 keeps all), got '1024'"),
    (dict(max_keypoints=1.5), "max_keypoints must be an integer >= 0 (0 keeps all), got 1.5"),
    (dict(max_keypoints=True), "max_keypoints must be an integer"),
    (dict(resize=(640,)), "resize must be (W, H) or the longer side, in whole px, got (640,)"),
    (dict(resize=(640.5, 480)), "resize must be (W, H) or the longer side, in whole px"),
    (dict(resize=640.0), "resize must be (W, H) or the longer side, in whole px"),
    (dict(resize=32), "resize needs W and H (or the longer side) of 64 to 8192 px, got 32"),
    (dict(resize=(640, 10000)), "resize needs W and H (or the longer side) of 64 to 8192 px"),
    (dict(resize="640x480"), "resize must be (W, H) or the longer side, in whole px")])
def test_python_api_sizes_of_the_wrong_type_are_refused_by_name(setting, says):
    """They failed deep inside detection with a TypeError that named no option."""
    with pytest.raises(ValueError, match=re.escape(says)):
        MatchOptions(method="ssn", **setting).validate()
    MatchOptions(method="ssn", max_keypoints=np.int64(512), resize=[np.int32(640), 480]).validate()
    MatchOptions(method="ssn", resize=np.int64(640)).validate()


@pytest.mark.parametrize("setting, says", [
    (dict(ransac_threshold=0.0), "ransac_threshold must be a finite number of px > 0, got 0.0"),
    (dict(ransac_threshold=-5), "ransac_threshold must be a finite number of px > 0, got -5"),
    (dict(ransac_threshold=float("nan")), "ransac_threshold must be a finite number of px > 0"),
    (dict(ransac_seed=-1), "ransac_seed must be an integer >= 0, got -1"),
    (dict(ransac_seed=2.5), "ransac_seed must be an integer >= 0, got 2.5"),
    (dict(max_side=-1), "max_side must be an integer >= 64 px (0 or None: no cap), got -1"),
    (dict(max_side=10), "max_side must be an integer >= 64 px"),
    (dict(max_side=float("nan")), "max_side must be an integer >= 64 px")])
def test_ransac_and_size_cap_settings_are_checked_up_front(setting, says):
    """OpenCV took a threshold <= 0 as 3 px without a word and a NaN one found no H; a bad seed
    failed after the features, naming no option; max_side 10 matched a photo at 64x64 and NaN
    turned the cap off."""
    with pytest.raises(ValueError, match=re.escape(says)):
        MatchOptions(method="ssn", **setting).validate()
    MatchOptions(method="ssn", max_side=None, ransac_seed=np.int64(3)).validate()
    MatchOptions(method="ssn", max_side=0, ransac_threshold=1).validate()

def test_unwritable_output_is_one_line_error_before_any_file(tmp_path, pair_files, capsys):
    p0, p1, _ = pair_files
    blocker = tmp_path / "afile"
    blocker.write_text("not a folder")
    out = tmp_path / "out.npz"
    with pytest.raises(SystemExit) as exc:  # found before any work is done
        run_cli("--image0", p0, "--image1", p1, "--method", "ssn",
                "--output", out, "--viz", blocker / "sub" / "m.png")
    assert exc.value.code == 2 and not out.exists()
    assert "a parent of it is a file" in capsys.readouterr().err
    with pytest.raises(OSError, match="cannot write .*a parent of it is a file"):
        save_npz(blocker / "x.npz", a=np.zeros(1))  # the writer says the same
    assert blocker.read_text() == "not a folder"


def test_a_folder_nothing_can_be_written_in_is_refused_before_any_file(tmp_path, pair_files,
                                                                        capsys):
    """/proc takes no new file, for root too (whom os.access lets write anywhere)."""
    p0, p1, _ = pair_files
    out = tmp_path / "out.npz"
    for flags in (["--output", out, "--viz", "/proc/gims_test/m.png"],
                  ["--pairs", tmp_path / "p.txt", "--output_dir", "/proc/gims_test"]):
        with pytest.raises(SystemExit) as exc:
            run_cli(*([] if "--pairs" in flags else [p0, p1]), "--method", "ssn", *flags)
        assert exc.value.code == 2 and not out.exists()
        assert "cannot write in /proc" in capsys.readouterr().err


@pytest.mark.parametrize("outputs, says", [
    (["--viz", "{a}"], "--viz {a} is the input --image0"),
    (["--output", "{b}.npz", "--warp_viz", "{b}"], "--warp_viz {b} is the input --image1"),
    (["--viz", "{d}/s.png", "--warp_viz", "{d}/./s.png"], "--viz and --warp_viz name the same"),
])
def test_an_output_that_would_replace_an_input_or_another_output_is_refused(
        tmp_path, pair_files, capsys, outputs, says):
    p0, p1, _ = pair_files
    names = dict(a=p0, b=p1, d=tmp_path)
    before = p0.read_bytes(), p1.read_bytes()
    with pytest.raises(SystemExit) as exc:
        run_cli(p0, p1, "--method", "ssn", *[o.format(**names) for o in outputs])
    assert exc.value.code == 2 and says.format(**names) in capsys.readouterr().err
    assert (p0.read_bytes(), p1.read_bytes()) == before


def test_the_no_argument_demo_runs_gims_and_writes_its_default_outputs(tmp_path):
    """Exactly what the README's first command runs: no arguments, outputs under outputs/."""
    proc = subprocess.run([sys.executable, str(match.__file__)], capture_output=True, text=True,
                          timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "method gims (weights from" in proc.stdout and "method gims:" in proc.stdout
    assert int(re.search(r"correct matches under the true homography \(<3 px\): (\d+)",
                         proc.stdout).group(1)) > 0
    assert (tmp_path / "outputs" / "demo_matches.png").is_file()
    with np.load(tmp_path / "outputs" / "demo_matches.npz") as z:
        assert str(z["method"]) == "gims" and "kept0" in z.files


def test_demo_method_says_why_it_is_not_gims(tmp_path):
    assert match.demo_method(tmp_path) == ("ssn", f"no car_hynet.pt in {tmp_path}, so SIFT + "
                                                  "ratio test")
    (tmp_path / "car_hynet.pt").write_bytes(b"x")
    assert match.demo_method(tmp_path)[0] == "scn"


def test_a_demo_with_a_mistyped_weights_folder_is_refused(tmp_path, capsys):
    assert match.main(["--weights", str(tmp_path / "wieghts")]) == 2
    err = capsys.readouterr().err
    assert err == f"error: --weights {tmp_path / 'wieghts'}: no such folder\n"


def test_graph_viz_on_a_demo_that_resolves_to_a_non_graph_method_is_an_error(tmp_path, capsys):
    assert match.main(["--weights", str(tmp_path), "--graph_viz", str(tmp_path / "g.png")]) == 2
    err = capsys.readouterr().err
    assert "--graph_viz needs a graph method, but the demo runs ssn" in err
    assert not (tmp_path / "g.png").exists()


def test_demo_runs_with_explicit_method_and_outputs(tmp_path):
    proc = subprocess.run([sys.executable, str(match.__file__), "--method", "ssn",
                           "--viz", str(tmp_path / "d.png"), "--output", str(tmp_path / "d.npz")],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "demo:" in proc.stdout and "correct matches" in proc.stdout
    assert (tmp_path / "d.png").is_file() and (tmp_path / "d.npz").is_file()


# match.py had no --ratio although evaluate.py had one and MatchOptions reads it.
@pytest.mark.parametrize("flag, low, high, counted", [
    ("ransac_threshold", 0.5, 8, lambda saved: saved["inliers"].sum()),
    ("ratio", 0.5, 0.95, lambda saved: (saved["matches"] >= 0).sum())])
def test_a_matching_flag_reaches_its_step(pair_files, tmp_path, flag, low, high, counted):
    """A tighter value keeps fewer inliers (the fit's threshold) or matches (the ratio test),
    and the .npz's settings record the value used."""
    p0, p1, _ = pair_files
    counts = {}
    for value in (low, high):
        out = tmp_path / f"m{value}.npz"
        assert run_cli("--image0", p0, "--image1", p1, "--method", "ssn", "--output", out,
                       "--max_keypoints", 300, f"--{flag}", value) == 0
        saved = np.load(out)
        counts[value] = int(counted(saved))
        assert json.loads(str(saved["settings"]))[flag] == value
    assert 0 < counts[low] < counts[high]

"""The speed benchmarks refuse bad flags and bad input files with one line on stderr, exit 2,
before any timing starts (bench_agc, bench_bf16, bench_carhynet_step, bench_frontend,
bench_matcher)."""
import functools
import json

import numpy as np
import pytest

from benchmark_scripts import load_benchmark


@functools.lru_cache(maxsize=None)
def _benchmark(name: str):
    return load_benchmark(name)


def one_line(err: str, fragment: str) -> None:
    assert err.count("\n") == 1 and err.startswith("error: "), err
    assert fragment in err, err


def refused(name: str, argv, capsys) -> str:
    """stderr of parse_args(argv), which must exit 2 without printing to stdout."""
    with pytest.raises(SystemExit) as exit_:
        _benchmark(name).parse_args(argv)
    assert exit_.value.code == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    return captured.err


def failed(name: str, argv, capsys) -> str:
    """stderr of main(argv), which must return 2."""
    assert _benchmark(name).main(argv) == 2
    return capsys.readouterr().err


FLAGS = [
    ("bench_agc", ["--size", "0", "0"], "--size: each value must be >= 1, got 0"),
    ("bench_agc", ["--size", "-400", "300"], "--size: each value must be >= 1, got -400"),
    ("bench_agc", ["--beta", "-1"], "--beta must be > 0"),
    ("bench_agc", ["--beta", "nan"], "--beta must be > 0 and finite, got nan"),
    ("bench_agc", ["--alpha", "-5"], "--alpha must be in [0, 100]"),
    ("bench_agc", ["--alpha", "nan"], "--alpha must be in [0, 100]"),
    ("bench_agc", ["--alpha", "200"], "--alpha must be in [0, 100]"),
    ("bench_agc", ["--theta", "-1"], "--theta must be >= 0"),
    ("bench_agc", ["--dim", "-3"], "--dim must be >= 1"),
    ("bench_agc", ["--dim", "0"], "--dim must be >= 1"),
    ("bench_agc", ["--repeats", "0"], "--repeats must be >= 1"),
    ("bench_agc", ["--repeats", "-2"], "--repeats must be >= 1"),
    ("bench_agc", ["--oracle_repeats", "0"], "--oracle_repeats must be >= 1"),
    ("bench_agc", ["--sizes", "0"], "--sizes: each value must be >= 1"),
    ("bench_agc", ["--sizes", "2000", "-1600"], "--sizes: each value must be >= 1, got -1600"),
    ("bench_agc", ["--image", "a.png", "--descriptors", "k.npz"], "give one or the other"),
    ("bench_bf16", ["--threads", "0"], "--threads must be in [1, "),
    ("bench_bf16", ["--threads", "-1"], "--threads must be in [1, "),
    ("bench_bf16", ["--threads", "100000"], "--threads must be in [1, "),
    ("bench_bf16", ["--sizes", "-5"], "--sizes: each value must be >= 1"),
    ("bench_bf16", ["--sizes", "0"], "--sizes: each value must be >= 1"),
    ("bench_bf16", ["--repeats", "0"], "--repeats must be >= 1"),
    ("bench_bf16", ["--repeats", "-1"], "--repeats must be >= 1"),
    ("bench_carhynet_step", ["--patches", "0"], "--patches: each value must be an even count"),
    ("bench_carhynet_step", ["--patches", "1"], "an even count >= 4"),
    ("bench_carhynet_step", ["--patches", "2"], "an even count >= 4"),
    ("bench_carhynet_step", ["--patches", "8", "3"], "got 3"),
    ("bench_carhynet_step", ["--patches", "-4"], "an even count >= 4"),
    ("bench_carhynet_step", ["--repeats", "0"], "--repeats must be >= 1"),
    ("bench_carhynet_step", ["--repeats", "-3"], "--repeats must be >= 1"),
    ("bench_carhynet_step", ["--threads", "0"], "--threads must be in [1, "),
    ("bench_carhynet_step", ["--threads", "100000"], "--threads must be in [1, "),
    ("bench_frontend", ["--device", "bogus"], "is not a device name"),
    ("bench_frontend", ["--device", "mps"], "runs on cpu or cuda only"),
    ("bench_frontend", ["--device", "cuda:99"], "--device cuda:99"),
    ("bench_frontend", ["--batch_sizes", "0"], "--batch_sizes: each value must be >= 1"),
    ("bench_frontend", ["--batch_sizes", "-8"], "--batch_sizes: each value must be >= 1"),
    ("bench_frontend", ["--repeats", "0"], "--repeats must be >= 1"),
    ("bench_frontend", ["--repeats", "-1"], "--repeats must be >= 1"),
    ("bench_frontend", ["--batch_sizes", "8", "--device", "cpu"], "neither --device"),
    ("bench_frontend", ["--batch_sizes", "8", "--skip_descriptors"], "--skip_descriptors"),
    ("bench_matcher", ["--sizes", "0"], "--sizes: each value must be >= 8"),
    ("bench_matcher", ["--sizes", "5"], "--sizes: each value must be >= 8"),
    ("bench_matcher", ["--sizes", "-10"], "--sizes: each value must be >= 8"),
    ("bench_matcher", ["--repeats", "0"], "--repeats: each value must be >= 1"),
    ("bench_matcher", ["--repeats", "3", "-1"], "--repeats: each value must be >= 1"),
    ("bench_matcher", ["--threads", "0"], "--threads must be in [1, "),
    ("bench_matcher", ["--worker", "100", "--variant", "bogus"], "invalid choice: 'bogus'"),
    ("bench_matcher", ["--worker", "3"], "--worker must be >= 8"),
]


@pytest.mark.parametrize("name, argv, fragment", FLAGS)
def test_bad_flags_are_one_line_errors(name, argv, fragment, capsys):
    one_line(refused(name, argv, capsys), fragment)


def test_a_good_device_flag_is_accepted():
    assert _benchmark("bench_frontend").parse_args(["--device", "cpu"]).device == "cpu"


def _npz(path, **arrays):
    np.savez(path, **arrays)
    return str(path)


def test_bench_agc_refuses_bad_descriptor_files(tmp_path, capsys):
    kp = np.zeros((30, 2))
    desc = np.ones((30, 8), np.float32)
    (tmp_path / "empty.npz").write_bytes(b"")
    (tmp_path / "text.npz").write_text("not a zip")
    (tmp_path / "folder").mkdir()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(open(_npz(tmp_path / "whole.npz", keypoints=kp, descriptors=desc),
                         "rb").read()[:200])
    cases = [
        (str(tmp_path / "missing.npz"), "missing.npz: no such file"),
        (str(tmp_path / "folder"), "is a folder; give an npz file"),
        (str(tmp_path / "empty.npz"), "empty.npz: not a readable npz file"),
        (str(tmp_path / "text.npz"), "text.npz: not a readable npz file"),
        (str(cut), "cut.npz: not a readable npz file"),
        (_npz(tmp_path / "wrong.npz", foo=kp), "wrong.npz: no keypoints or descriptors"),
        (_npz(tmp_path / "nodesc.npz", keypoints=kp), "nodesc.npz: no descriptors"),
        (_npz(tmp_path / "mismatch.npz", keypoints=kp, descriptors=desc[:10]),
         "are not (N,2), (N,D) and (N,)"),
        (_npz(tmp_path / "flat.npz", keypoints=kp[:, 0], descriptors=desc),
         "are not (N,2), (N,D) and (N,)"),
        (_npz(tmp_path / "scores.npz", keypoints=kp, descriptors=desc, scores=np.ones(3)),
         "scores (3,)"),
        (_npz(tmp_path / "none.npz", keypoints=kp[:0], descriptors=desc[:0]),
         "no keypoints in"),
    ]
    for path, fragment in cases:
        one_line(failed("bench_agc", ["--descriptors", path, "--no_memory"], capsys), fragment)


def test_bench_agc_refuses_a_bad_image_without_opencv_noise(tmp_path, capsys):
    (tmp_path / "x.png").write_text("not a png")
    one_line(failed("bench_agc", ["--image", str(tmp_path / "missing.png")], capsys),
             "image not found")
    one_line(failed("bench_agc", ["--image", str(tmp_path / "x.png")], capsys),
             "cannot decode")


def test_bench_agc_still_runs_on_a_descriptor_file(tmp_path, capsys):
    rng = np.random.default_rng(0)
    path = _npz(tmp_path / "k.npz", keypoints=rng.uniform(0, 200, (40, 2)),
                descriptors=rng.standard_normal((40, 8)).astype(np.float32))
    argv = ["--descriptors", path, "--sizes", "20", "--repeats", "1", "--no_memory"]
    assert _benchmark("bench_agc").main(argv) == 0
    assert "40 keypoints available" in capsys.readouterr().out


def test_bench_carhynet_step_checks_data_before_timing(tmp_path, capsys, monkeypatch):
    import cv2
    mod = _benchmark("bench_carhynet_step")
    # Any timing would be a bug here: every case must stop at the --data check.
    monkeypatch.setattr(mod, "time_steps", lambda *a: pytest.fail("timed before --data check"))
    (tmp_path / "empty").mkdir()
    few = tmp_path / "few"
    few.mkdir()
    for i in range(3):
        cv2.imwrite(str(few / f"{i}.png"), np.full((80, 80, 3), 40 * i, np.uint8))
    cases = [(tmp_path / "missing", "image source not found"),
             (tmp_path / "empty", "no readable images"),
             (few, "3 readable image(s); 270 are needed")]
    for data, fragment in cases:
        one_line(failed("bench_carhynet_step", ["--data", str(data)], capsys), fragment)


def test_bench_frontend_refuses_a_bad_image(tmp_path, capsys):
    one_line(failed("bench_frontend", ["--image", str(tmp_path / "missing.png")], capsys),
             "image not found")
    one_line(failed("bench_frontend", ["--image", str(tmp_path)], capsys), "not a file")


def test_bench_matcher_checks_the_json_path_first(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    one_line(refused("bench_matcher", ["--json", str(tmp_path)], capsys), "is a folder")
    one_line(refused("bench_matcher", ["--json", str(tmp_path / "file" / "x.json")], capsys),
             "a parent of it is a file")


def test_bench_matcher_reports_a_failed_worker_in_one_line(capsys):
    mod = _benchmark("bench_matcher")
    with pytest.raises(mod.WorkerError, match="--worker must be >= 8"):
        mod.run_size(3, 1, 1, False)              # the worker refuses it before importing torch


def test_bench_matcher_worker_failure_and_json_output(tmp_path, capsys, monkeypatch):
    mod = _benchmark("bench_matcher")

    def fail(n, repeats, threads, warmup, variant="random"):
        raise mod.WorkerError(f"the {variant} worker for {n} keypoints failed: MemoryError")
    monkeypatch.setattr(mod, "run_size", fail)
    out = tmp_path / "out" / "bm.json"
    one_line(failed("bench_matcher", ["--sizes", "100", "--json", str(out)], capsys),
             "worker for 100 keypoints failed: MemoryError")
    assert not out.exists()

    result = {"variant": "random", "median_s": 1.0, "sage_s": 0.1, "attention_s": 0.5,
              "sinkhorn_and_rest_s": 0.4, "peak_rss_mb": 500.0, "forward_peak_mb": 10.0,
              "mean_degree": 8.0, "sage_backend": "dgl", "threads": 1}
    monkeypatch.setattr(mod, "run_size", lambda n, *a: dict(result, keypoints=n))
    assert mod.main(["--sizes", "100", "--json", str(out)]) == 0
    assert json.loads(out.read_text())[0]["keypoints"] == 100
    assert [p.name for p in out.parent.iterdir()] == ["bm.json"]   # no temporary left

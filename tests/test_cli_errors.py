"""Every user-facing script refuses a bad flag with one line on stderr and exit status 2."""
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# (module, argv that argparse itself refuses, argv that the script's own check refuses)
SCRIPTS = [
    ("match", ["--bogus"], ["--output", "matches.txt"]),
    ("evaluate", ["--set", "nope"], ["--set", "samples", "--methods", "sift"]),
    ("train", ["--model", "gims", "--bogus"], ["--model", "gims", "--neg_weight", "-2"]),
    ("export_onnx", ["--bogus"], None),
    ("training.device_run", ["train", "--bogus"], None),
    ("datasets.grow_pair_cache", [], None),                  # --data is required
]


def refusal(module, argv, capsys) -> str:
    with pytest.raises(SystemExit) as exit_:
        importlib.import_module(module).parse_args(argv)
    assert exit_.value.code == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    return captured.err


@pytest.mark.parametrize("module, parser_argv, check_argv", SCRIPTS)
def test_bad_flags_are_one_line_errors(module, parser_argv, check_argv, capsys):
    for argv in [parser_argv, check_argv]:
        if argv is None:
            continue
        err = refusal(module, argv, capsys)
        assert err.count("\n") == 1 and err.startswith("error: "), err
        assert "usage:" not in err and err.rstrip().endswith("--help)")


@pytest.mark.parametrize("module, flag", [("match", "--weights"), ("evaluate", "--weights"),
                                          ("train", "--carhynet_weights")])
def test_a_weight_file_given_for_the_weights_folder_is_refused_by_name(module, flag, capsys):
    """``--weights weights/car_hynet.pt`` read as a missing weights/car_hynet.pt/car_hynet.pt,
    and evaluate.py then skipped every learned method."""
    argv = {"match": [], "evaluate": ["--set", "samples"], "train": ["--model", "gims"]}[module]
    err = refusal(module, [*argv, flag, str(ROOT / "weights" / "car_hynet.pt")], capsys)
    assert f"error: {flag} " in err and "car_hynet.pt is a file, not a folder" in err


def test_the_python_api_refuses_a_weight_file_for_the_folder_too():
    from models.weights import WeightsNotFoundError, load_carhynet
    with pytest.raises(WeightsNotFoundError, match="car_hynet.pt is a file; --weights takes the "
                                                   "folder"):
        load_carhynet(ROOT / "weights" / "car_hynet.pt")


def test_help_still_prints_the_usage(capsys):
    with pytest.raises(SystemExit) as exit_:
        importlib.import_module("match").parse_args(["--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: ") and "--image0" in out


def test_train_refuses_every_numeric_flag_out_of_range(capsys):
    """Each flag of train.py's range tables, one value outside its range (NaN too), is
    refused by the parser itself: before any data work or run folder."""
    train = importlib.import_module("train")
    assert set(train.RANGES) | set(train.LIST_RANGES) >= {"lr", "weight_decay", "batch_size",
                                                          "match_threshold", "size"}
    bad = {"alpha": "101", "match_threshold": "1", "pair_workers": "2"}
    for name in train.RANGES:
        value = bad.get(name, "-1")
        err = refusal("train", ["--model", "gims", "--data", "x", f"--{name}", value], capsys)
        assert err.startswith(f"error: --{name} must be ") and err.count("\n") == 1, err
    err = refusal("train", ["--model", "gims", "--data", "x", "--lr", "nan"], capsys)
    assert "--lr must be >= 0, got nan" in err
    for name, argv in (("size", ["32", "480"]), ("val_seeds", ["0", "-1"]),
                       ("val_ransac_seeds", ["-2"])):
        err = refusal("train", ["--model", "gims", "--data", "x", f"--{name}", *argv], capsys)
        assert err.startswith(f"error: --{name}: each value must be ") and err.count("\n") == 1
    # counts of threads and processes are capped: 100000 threads took the machine's whole
    # process limit (no shell could fork until they were killed)
    for name in ("threads", "procs", "cache_workers"):
        err = refusal("train", ["--model", "gims", "--data", "x", f"--{name}", "100000"], capsys)
        assert err.startswith(f"error: --{name} must be in [") and "cores" in err, err
    # the edges of the ranges still parse: lr 0 validates the start, val_every 0 never,
    # threads 0 is one a core
    args = train.parse_args(["--model", "gims", "--data", "x", "--lr", "0", "--val_every", "0",
                             "--alpha", "100", "--match_threshold", "0", "--pair_workers", "0",
                             "--threads", "0"])
    assert args.lr == 0 and args.val_every == 0 and args.threads == 0


@pytest.mark.parametrize("argv", [
    ["--seed", "-1"], ["--ransac_seed", "-1"], ["--min_matches", "-1"],
    ["--correct_threshold", "0"], ["--eval_size", "0", "0"], ["--grid_beta", "10,-1"],
    ["--grid_alpha", "200"], ["--grid_theta", "-1"],
    ["--beta", "nan"], ["--beta", "0"], ["--beta", "inf"], ["--alpha", "-1"],  # AGC_RANGES
    ["--theta", "-1"], ["--workers", "100000"],
])
def test_evaluate_refuses_protocol_values_out_of_range(argv, capsys):
    err = refusal("evaluate", ["--set", "samples", *argv], capsys)
    assert err.startswith("error: --") and err.count("\n") == 1, err


@pytest.mark.parametrize("module, required", [("match", []), ("evaluate", ["--set", "samples"])])
def test_the_shared_matching_flags_are_refused_alike_before_any_work(module, required, capsys):
    """match.py and evaluate.py take the matching flags from matching.flags: each value outside
    its range is the same one-line usage error in both, naming the flag (match.py used to print
    the demo's first line, then "AGC's beta must be ...")."""
    from matching.flags import MATCH_RANGES
    assert set(MATCH_RANGES) == {"ratio", "ransac_threshold", "refit_px", "match_threshold",
                                 "beta", "alpha", "theta"}
    bad = {"ratio": "1.5", "match_threshold": "1", "alpha": "101", "ransac_threshold": "inf"}
    for name in MATCH_RANGES:
        err = refusal(module, [*required, f"--{name}", bad.get(name, "-1")], capsys)
        assert err.startswith(f"error: --{name} must be ") and err.count("\n") == 1, err
    err = refusal(module, [*required, "--ratio", "nan"], capsys)
    assert err.startswith("error: --ratio must be in (0, 1], got nan")
    err = refusal(module, [*required, "--size_dustbin", "-1", "8"], capsys)
    assert err.startswith("error: --size_dustbin needs slope >= 0 and from > 0 px, got (-1, 8)")
    args = importlib.import_module(module).parse_args([*required, "--ratio", "1",
                                                       "--match_threshold", "0"])
    assert args.ratio == 1 and args.match_threshold == 0      # the edges still parse


def test_match_and_evaluate_build_the_same_options_from_the_same_flags():
    from matching.flags import match_options
    import evaluate
    import match
    flags = ["--ratio", "0.7", "--mutual", "--beta", "20", "--alpha", "5", "--theta", "3",
             "--match_threshold", "0.1", "--size_dustbin", "0.5", "16", "--estimator", "magsac",
             "--ransac_threshold", "2", "--refit_px", "1.5", "--refine"]
    fields = dict(method="gims", max_keypoints=512, device="cpu")
    from_match = match_options(match.parse_args(flags), **fields)
    from_evaluate = match_options(evaluate.parse_args(["--set", "samples", *flags]), **fields)
    assert from_match == from_evaluate
    assert (from_match.ratio, from_match.size_dustbin, from_match.estimator) == (0.7, (0.5, 16),
                                                                                "magsac")


def test_device_run_refuses_every_numeric_flag_out_of_range(capsys):
    """The same for the prepared GPU run's verbs: a bad value costs a line here, not a device
    start and a failed worker there."""
    device_run = importlib.import_module("training.device_run")
    bad = {"alpha": "101", "quality": "101"}
    verbs = (("train", device_run.TRAIN_RANGES, ["--data", "x", "--out", "y", "--device", "cpu"]),
             ("pack", device_run.PACK_RANGES, ["--data", "x"]))
    for verb, ranges, required in verbs:
        for name in ranges:
            err = refusal("training.device_run",
                          [verb, *required, f"--{name}", bad.get(name, "-1")], capsys)
            assert err.startswith(f"error: --{name} must be ") and err.count("\n") == 1, err
    err = refusal("training.device_run", ["train", "--data", "x", "--out", "y", "--device",
                                          "cpu", "--size", "640", "32"], capsys)
    assert err.startswith("error: --size: each value must be in [64, 8192]")
    args = device_run.parse_args(["train", "--data", "x", "--out", "y", "--device", "cpu",
                                  "--workers", "0", "--reserve_s", "0", "--alpha", "0"])
    assert args.workers == 0 and args.alpha == 0         # the edges still parse


def test_report_errors_turns_expected_errors_into_one_line_and_keeps_bugs_loud(capsys):
    from datasets.errors import DatasetError
    from matching.cli import report_errors

    def raising(exc):
        def work():
            raise exc
        return work
    assert report_errors(lambda: 0) == 0
    for exc in (ValueError("bad\nvalue\n  on lines"), FileNotFoundError("gone.npz"),
                DatasetError("no images in d")):
        assert report_errors(raising(exc)) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("error: ")
    report_errors(raising(ValueError("bad\nvalue\n  on lines")))
    assert capsys.readouterr().err == "error: bad value on lines\n"
    assert report_errors(raising(KeyboardInterrupt())) == 130
    assert capsys.readouterr().err == "interrupted\n"
    with pytest.raises(ZeroDivisionError):                 # a bug: its traceback is kept
        report_errors(raising(ZeroDivisionError()))
    assert report_errors(raising(KeyError("x")), errors=(KeyError,)) == 2


def test_a_failed_allocation_is_one_line_and_other_runtime_errors_stay_loud(capsys):
    """match.py --resize 100000 ended in OpenCV's 'Insufficient memory' traceback: too large an
    input or setting for the machine is the user's to change, not a bug."""
    import cv2
    from matching.cli import report_errors

    def raising(exc):
        def work():
            raise exc
        return work
    for exc in (MemoryError(), cv2.error("OpenCV(4.11.0) alloc.cpp:73: error: (-4:Insufficient "
                                         "memory) Failed to allocate 22500000000 bytes"),
                RuntimeError("[enforce fail at alloc_cpu.cpp:83] data. DefaultCPUAllocator: "
                             "can't allocate memory: you tried to allocate 40000000000 bytes."),
                RuntimeError("CUDA out of memory. Tried to allocate 20.00 GiB")):
        assert report_errors(raising(exc)) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: out of memory (") and err.count("\n") == 1, err
        assert err.rstrip().endswith("fewer keypoints or a smaller size need less")
    assert "(MemoryError)" in (report_errors(raising(MemoryError())), capsys.readouterr().err)[1]
    for bug in (RuntimeError("shape mismatch"), cv2.error("(-215:Assertion failed) !empty()")):
        with pytest.raises(type(bug)):                     # not an allocation: a bug, loud
            report_errors(raising(bug))
    with pytest.raises(MemoryError):                       # --debug keeps the traceback
        report_errors(raising(MemoryError()), debug=True)


def test_a_long_error_keeps_its_end_where_the_advice_stands(capsys):
    """Messages were cut at 300 characters: one naming three paths under a deep folder lost
    its "give another --output_dir" (the batch's refusal of a foreign .npz, seen under
    pytest-xdist's longer temporary folders). The middle of a huge message goes instead."""
    from matching.cli import MESSAGE_HEAD, MESSAGE_TAIL, report_errors, shortened
    deep = "/home/someone/" + "projects/" * 20
    message = f"{deep}out/a_b.npz holds the pair {deep}a.png {deep}b.png: give another --output_dir"
    assert 300 < len(message) <= MESSAGE_HEAD + MESSAGE_TAIL
    assert shortened(message) == message

    def work():
        raise ValueError(message)
    report_errors(work)
    assert capsys.readouterr().err == f"error: {message}\n"
    keys = " ".join(f"layer{i}.weight" for i in range(2000))   # a state_dict report's size
    short = shortened(f"missing keys: {keys}; the file is not a GIMS matcher")
    assert len(short) == MESSAGE_HEAD + 5 + MESSAGE_TAIL
    assert short.startswith("missing keys: layer0.weight") and " ... " in short
    assert short.endswith("; the file is not a GIMS matcher")


def test_a_script_shows_warnings_as_one_line():
    """In a process of its own: pytest records warnings itself, so none would be shown here."""
    code = ("import warnings\nfrom matching.cli import report_errors\n"
            "report_errors(lambda: warnings.warn('skipping\\nunreadable image x.png') or 0)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, timeout=60)
    assert done.returncode == 0 and done.stderr == "warning: skipping unreadable image x.png\n"


def test_check_ranges_skips_a_flag_left_at_none_also_a_list_flag():
    import argparse

    from matching.cli import at_least, check_ranges
    p = argparse.ArgumentParser()
    check_ranges(p, argparse.Namespace(n=None, sizes=None), {"n": at_least(1)},
                 {"sizes": at_least(1)})


def test_output_file_error_says_why_a_path_cannot_be_written_as_a_file(tmp_path):
    from matching.cli import output_file_error
    (tmp_path / "afile").write_text("")
    assert output_file_error("out", None) is None
    assert output_file_error("out", tmp_path / "new" / "deeper" / "x.npz") is None  # made later
    assert output_file_error("out", tmp_path) == f"--out {tmp_path} is a folder; give a file name"
    assert output_file_error("out", tmp_path / "afile" / "x.npz") == \
        f"--out {tmp_path}/afile/x.npz: a parent of it is a file ({tmp_path}/afile)"


def test_evaluate_help_says_each_default_once(capsys):
    """argparse's ArgumentDefaultsHelpFormatter added "(default: 0.8)" after a help that says
    "default 0.8", and "(default: None)" after one that says what None means."""
    with pytest.raises(SystemExit):
        importlib.import_module("evaluate").parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())     # argparse's line breaks undone
    assert "(default: None)" not in text and "(default: False)" not in text
    assert "second's (default 0.8) --mutual" in text          # matching.flags' own wording
    assert "seed for drawn pair lists (default: 0)" in text   # argparse's, a 0 kept

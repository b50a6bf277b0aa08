"""Every user-facing script refuses a bad flag with one line on stderr and exit status 2."""
import importlib

import pytest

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


def test_help_still_prints_the_usage(capsys):
    with pytest.raises(SystemExit) as exit_:
        importlib.import_module("match").parse_args(["--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: ") and "--image0" in out

"""The argument parser of the user-facing scripts: a bad flag is one line on stderr, exit 2.

argparse's own parser prints the whole usage block (15 lines for match.py) before the message,
which buries the one line that says what is wrong. The scripts' other refusals ("error: cannot
decode x.png as an image") are single lines, so flag errors are made to look the same.

Beside the parser, the checks every script shares, so that a flag means the same everywhere:
value ranges (``check_ranges``, ``AGC_RANGES``, ``up_to_cores``), output paths
(``check_file_flags``, ``check_folder_flags``), devices (``device_error``), a main body
whose expected errors are one line (``report_errors``, ``shortened``), warnings that are one
line too (``one_line_warnings``), and help that says each default once
(``DefaultsHelpFormatter``). The matching flags themselves are in matching.flags.
"""
from __future__ import annotations

import argparse
import numbers
import os
import sys
import tempfile
import warnings
from pathlib import Path


class OneLineErrorParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose ``error`` prints one line and points at ``--help``.

    Sub-parsers made by ``add_subparsers().add_parser`` are of this class too.
    """

    def error(self, message: str):  # argparse calls this for every parsing and p.error() failure
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """argparse's "(default: X)" after each flag's help, except where the help already says
    its default in its own words ("default 0.8", "default: the weights' own"), which the
    shared matching flags (matching.flags) do; "(default: None)" and "(default: False)" say
    nothing a reader can use and are left out as well."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default is None or action.default is False:
            return text
        return super()._get_help_string(action)


def typed_dests(parser: argparse.ArgumentParser, argv) -> set[str]:
    """The destinations that ``argv`` sets itself (abbreviated flags included), as opposed to
    those left at their defaults. ``argv`` must already parse."""
    unset = object()
    namespace = argparse.Namespace(**{a.dest: unset for a in parser._actions
                                      if a.dest != argparse.SUPPRESS})
    parser.parse_args(argv, namespace=namespace)   # argparse fills in no default that is set
    return {k for k, v in vars(namespace).items() if v is not unset}


def is_whole_number(value) -> bool:
    """An integer (a numpy one too), not a bool, a float or a string."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def at_least(low):
    """(test, its wording) of a range: value >= low."""
    return lambda v: v >= low, f">= {low}"


def between(low, high):
    """(test, its wording) of a range: low <= value <= high."""
    return lambda v: low <= v <= high, f"in [{low}, {high}]"


def above(low):
    """(test, its wording) of a range: value > low."""
    return lambda v: v > low, f"> {low}"


def up_to_cores(per_core: int = 4, least: int = 1):
    """(test, wording) of a thread, process or worker count: ``least`` (1, or 0 where 0 means
    'as many as the cores') to ``per_core`` x this machine's cores. torch.set_num_threads
    refuses 0, and an absurd count (100000) of threads or processes exhausts the machine's
    process limit, so that no command can start until they are killed."""
    most = per_core * (os.cpu_count() or 1)
    return (lambda v: least <= v <= most,
            f"in [{least}, {most}] ({per_core}x this machine's cores)")


# The AGC settings a Matcher accepts (matching.pipeline.check_agc_settings); the scripts'
# --beta/--alpha/--theta flags are held to the same ranges before any work. An infinite
# radius would join every keypoint to every other (10^8 edges at 10,000 keypoints).
AGC_RANGES = {"beta": (lambda v: 0 < v < float("inf"), "> 0 and finite"),
              "alpha": (lambda v: 0 <= v <= 100, "in [0, 100]"), "theta": at_least(0)}


def check_ranges(p: argparse.ArgumentParser, args: argparse.Namespace, ranges: dict,
                 list_ranges: dict | None = None) -> None:
    """p.error (one line, exit 2) on the first flag outside its range.

    ``ranges`` maps a flag's dest to ``(test, wording)`` (``at_least``, ``above``, or a pair of
    one's own); ``list_ranges`` does the same for flags that hold a list, value by value. Each
    test is a comparison that NaN fails, so NaN is refused too; a flag left at None is skipped.
    """
    for name, (ok, what) in ranges.items():
        value = getattr(args, name)
        if value is not None and not ok(value):
            p.error(f"--{name} must be {what}, got {value:g}")
    for name, (ok, what) in (list_ranges or {}).items():
        bad = [v for v in getattr(args, name) or () if not ok(v)]
        if bad:
            p.error(f"--{name}: each value must be {what}, got {bad[0]:g}")


def nearest_existing(path) -> Path | None:
    """``path`` or its closest ancestor that exists (None when none does); what a write that
    makes the missing folders will run into first."""
    return next((q for q in (Path(path), *Path(path).absolute().parents) if q.exists()), None)


def output_file_error(flag: str, path) -> str | None:
    """Why ``--flag path`` cannot be written as a file, in one line, or None (also for an
    unset flag): it is a folder, or a parent of it is a file. Checked before the work, since
    the write comes after it; missing parent folders are made by the write."""
    if not path:
        return None
    path = Path(path)
    if path.is_dir():
        return f"--{flag} {path} is a folder; give a file name"
    parent = nearest_existing(path.absolute().parent)
    if parent is not None and not parent.is_dir():
        return f"--{flag} {path}: a parent of it is a file ({parent})"
    return unwritable_folder_error(flag, path, parent)


def unwritable_folder_error(flag: str, path, parent: Path | None) -> str | None:
    """Why nothing can be made in ``parent`` (the nearest existing folder of ``--flag path``),
    or None: a file is created there and removed, which answers for permissions, read-only
    disks and pseudo file systems alike (os.access answers yes to root everywhere)."""
    if parent is None:
        return None
    try:
        with tempfile.TemporaryFile(dir=parent):
            pass
    except OSError as exc:
        return f"--{flag} {path}: cannot write in {parent} ({exc.strerror or exc})"
    return None


def same_file_error(outputs: dict, inputs: dict) -> str | None:
    """Why two of ``outputs`` ({flag: path}, unset ones None) would write one file, or one
    would replace an input ({flag: path}), in one line; None when all differ."""
    seen = {}
    for flag, path in outputs.items():
        if not path:
            continue
        key = Path(path).resolve()
        for name, source in inputs.items():
            if source and Path(source).resolve() == key:
                return f"--{flag} {path} is the input {name}; give another file name"
        if key in seen:
            return f"--{seen[key]} and --{flag} name the same file {path}"
        seen[key] = flag
    return None


def check_file_flags(p: argparse.ArgumentParser, args: argparse.Namespace, flags) -> None:
    """p.error (one line, exit 2) on the first output-file flag ``output_file_error`` refuses."""
    for flag in flags:
        problem = output_file_error(flag, getattr(args, flag))
        if problem:
            p.error(problem)


def check_folder_flags(p: argparse.ArgumentParser, args: argparse.Namespace, flags,
                       written=()) -> None:
    """p.error (one line, exit 2) when a folder flag names an existing file, or a folder below
    one, or, for the ``written`` flags, a folder nothing can be written in (read-only): its
    mkdir or first file would fail only later, after the data work (train.py --export: after
    the training; evaluate.py --output: after every pair). Unset flags are skipped."""
    for flag in flags:
        value = getattr(args, flag)
        if not value:
            continue
        problem = folder_error(f"--{flag}", value)
        if problem is None and flag in written:
            problem = unwritable_folder_error(flag, value, nearest_existing(value))
        if problem:
            p.error(problem)


def folder_error(flag: str, value) -> str | None:
    """Why ``value`` cannot be (made) a folder, in one line, or None: it is a file, or a
    parent of it is (its mkdir would fail only later, after other work)."""
    if Path(value).exists() and not Path(value).is_dir():
        return f"{flag} {value} is a file, not a folder"
    parent = nearest_existing(value)
    if parent is not None and not parent.is_dir():
        return f"{flag} {value}: a parent of it is a file ({parent})"
    return None


def device_error(flag: str, value: str) -> str | None:
    """Why ``--flag value`` names no device this project can run on here, in one line, or
    None when it does: cpu, cuda or cuda:N with N below this machine's CUDA device count.

    Checked before any work: torch would refuse a bad name only at the first tensor moved
    there, with its list of twenty device types, or (mps, xla, ...) run code this project
    was never tested on.
    """
    import torch
    try:
        device = torch.device(value)
    except (RuntimeError, TypeError):
        return f"--{flag} {value!r} is not a device name (cpu, cuda or cuda:N)"
    if device.type not in ("cpu", "cuda"):
        return f"--{flag} {value}: this project runs on cpu or cuda only"
    if device.type == "cuda" and not torch.cuda.is_available():
        return f"--{flag} {value}: this torch build sees no CUDA device (use cpu)"
    if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
        return f"--{flag} {value}: this machine has {torch.cuda.device_count()} CUDA device(s)"
    return None


def _warning_line(message, category, filename, lineno, line=None) -> str:
    return f"warning: {' '.join(str(message).split())}\n"


def one_line_warnings(*_ignored) -> None:
    """Show every warning of this process as one line, ``warning: <message>``.

    Python's default is two lines: the file and line that warned, then that line's source. In a
    spawned data worker that source is torch's fetch loop, which tells a script's user nothing;
    the message (it names the file or setting) is what they need. Meant for the scripts' own
    processes and their workers: it takes and ignores arguments so that it can also be a
    DataLoader ``worker_init_fn`` or a Pool ``initializer``.
    """
    warnings.formatwarning = _warning_line


# A message's first and last characters kept when it is shortened. Its end is kept because
# that is where the advice stands ("give another --output_dir"), after the paths a message
# names, which on a user's machine can take 300 characters on their own.
MESSAGE_HEAD, MESSAGE_TAIL = 600, 300


def shortened(text: str) -> str:
    """``text``, or its first MESSAGE_HEAD and last MESSAGE_TAIL characters around " ... "
    when it is longer (torch's report of a mismatched state_dict names every key)."""
    if len(text) <= MESSAGE_HEAD + MESSAGE_TAIL + 5:
        return text
    return f"{text[:MESSAGE_HEAD]} ... {text[-MESSAGE_TAIL:]}"


def report_errors(work, errors: tuple = (), debug: bool = False) -> int:
    """Run ``work()`` (returns the exit status) as a script's main body.

    ValueError, OSError, DatasetError (a file or folder that is missing, unreadable or of the
    wrong kind; the message names it) and ``errors`` are one line on stderr and exit 2; Ctrl-C
    is "interrupted" and 130. A failed allocation (``out_of_memory``: too large an input or
    setting) is one line and exit 2 too. Any other exception is a bug and keeps its traceback.
    A message that spans lines (torch's state_dict report) is joined into one line and
    ``shortened``. Warnings are one line too (``one_line_warnings``). ``debug`` (a script's
    --debug) lets every error and warning keep its traceback.
    """
    from datasets.errors import DatasetError
    if not debug:
        one_line_warnings()
    try:
        return work()
    except (ValueError, OSError, DatasetError, *errors) as exc:
        if debug:
            raise
        print(f"error: {shortened(_one_line(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if debug or not out_of_memory(exc):
            raise
        what = _one_line(exc) or type(exc).__name__     # MemoryError() says nothing
        print(f"error: out of memory ({shortened(what)}): fewer keypoints or a smaller size "
              "need less", file=sys.stderr)
        return 2


def _one_line(exc: BaseException) -> str:
    """The exception's message with its line breaks and runs of spaces made single spaces."""
    return " ".join(str(exc).split())


def out_of_memory(exc: BaseException) -> bool:
    """Whether ``exc`` is an allocation that failed, Python's, OpenCV's or torch's (CPU or
    CUDA): an input or setting too large for this machine, not a bug."""
    if isinstance(exc, MemoryError):
        return True
    text = str(exc)
    if type(exc).__module__ == "cv2":            # cv2.error, code -4 (StsNoMem)
        return "Insufficient memory" in text
    return isinstance(exc, RuntimeError) and ("can't allocate memory" in text
                                              or "out of memory" in text)

"""Plant known bugs one at a time in a copy of the repository and check the test suite fails.

    python benchmarks/mutation_check.py            # all planted bugs, the tests that guard them
    python benchmarks/mutation_check.py --full     # run the whole suite against each bug

Each mutation is an exact source edit. Every target text is checked against the current files
before anything is copied or run (one line naming a stale one), so the check cannot silently
test nothing. The copy holds the tracked files plus the shipped weights; the repository itself
is never touched. Prints one line per bug and "N of M caught"; exits 1 when a bug survives.
Not part of the default test run (a few minutes on 2 cores).
"""
from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from matching.cli import OneLineErrorParser  # noqa: E402


@dataclass(frozen=True)
class Mutation:
    name: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]      # the tests meant to catch it (the --full run uses all)


MUTATIONS = (
    Mutation("kept-vertex mapping dropped in _gnn_match", "matching/pipeline.py",
             "matches[kept0[ok]] = kept1[m_local[ok]]",
             "matches[np.flatnonzero(ok)] = m_local[ok]",
             ("tests/test_pipeline.py",)),
    Mutation("optimiser state not restored on resume", "training/loop.py",
             '    opt.load_state_dict(ckpt["optimizer"])\n', "",
             ("tests/test_training.py::test_resumed_matcher_run_equals_an_uninterrupted_one",)),
    Mutation("model state not restored on resume", "training/loop.py",
             '    model.load_state_dict(checkpoint.model_state(ckpt, out / "last.pt"))\n', "",
             ("tests/test_training.py::test_resumed_matcher_run_equals_an_uninterrupted_one",)),
    Mutation("last partial batch dropped in descriptor inference", "models/carhynet.py",
             "for start in range(0, len(patches), batch_size):",
             "for start in range(0, len(patches) - batch_size + 1, batch_size):",
             ("tests/test_pipeline.py",)),
    Mutation("every exception in the evaluation harness taken as a failed pair",
             "evaluation/harness.py",
             'error=f"{type(exc).__name__}: {exc}")', 'error="")',
             ("tests/test_evaluate.py::test_a_crash_is_an_error_not_a_failed_pair",)),
    Mutation("a bug in one pair of match.py --pairs stops the batch", "matching/batch.py",
             "        except Exception as exc:\n",
             "        except (ImageError, ValueError, RuntimeError, OSError) as exc:\n",
             ("tests/test_match_batch.py::"
              "test_a_pair_that_raises_is_an_error_and_the_others_still_run",)),
)


def copy_repository(target: Path) -> None:
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.split()
    for name in files:
        src = ROOT / name
        if src.is_file():
            dst = target / name
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst)


def stale_mutations(root: Path = ROOT) -> list[str]:
    """One line per mutation whose target text is not found exactly once under ``root``."""
    stale = []
    for mutation in MUTATIONS:
        path = root / mutation.path
        found = path.read_text().count(mutation.old) if path.is_file() else 0
        if found != 1:
            stale.append(f"mutation {mutation.name!r}: target text found {found} times in "
                         f"{mutation.path}; update the script")
    return stale


def apply(copy: Path, mutation: Mutation) -> str:
    path = copy / mutation.path
    text = path.read_text()
    if text.count(mutation.old) != 1:
        raise SystemExit(f"mutation {mutation.name!r}: target text found "
                         f"{text.count(mutation.old)} times in {mutation.path}; update the script")
    path.write_text(text.replace(mutation.old, mutation.new))
    return text


def run_tests(copy: Path, tests: tuple[str, ...]) -> int:
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tests]
    return subprocess.run(cmd, cwd=copy, capture_output=True, text=True).returncode


def main(argv=None) -> int:
    p = OneLineErrorParser(description=__doc__.split("\n")[0])
    p.add_argument("--full", action="store_true", help="run the whole suite for each bug")
    args = p.parse_args(argv)
    stale = stale_mutations()
    if stale:                   # before minutes of copying and clean tests
        print(f"error: {stale[0]}", file=sys.stderr)
        return 2
    caught = 0
    with tempfile.TemporaryDirectory(prefix="gims-mutants-") as tmp:
        copy = Path(tmp)
        copy_repository(copy)
        clean = ("tests",) if args.full else tuple(t for m in MUTATIONS for t in m.tests)
        if run_tests(copy, tuple(dict.fromkeys(clean))) != 0:
            raise SystemExit("the unmutated copy already fails these tests: fix that first")
        for mutation in MUTATIONS:
            original = apply(copy, mutation)
            rc = run_tests(copy, ("tests",) if args.full else mutation.tests)
            (copy / mutation.path).write_text(original)
            caught += rc != 0
            print(f"{'caught  ' if rc else 'SURVIVED'} {mutation.name}")
    print(f"{caught} of {len(MUTATIONS)} planted bugs caught")
    return 0 if caught == len(MUTATIONS) else 1


if __name__ == "__main__":
    sys.exit(main())

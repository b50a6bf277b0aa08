"""Which code made a run or a table: the git commit of this checkout, and whether it had
uncommitted changes. Recorded in train.py's args (so in every checkpoint, args.json and the
exported weights' meta) and in evaluate.py's summary.json."""
from __future__ import annotations

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def code_version() -> dict:
    """{'commit': 40 hex digits, 'modified': bool} of the checkout this code runs from, or
    {'commit': None, 'why': ...} outside a git checkout (an installed copy, no git)."""
    try:
        commit = _git("rev-parse", "HEAD")
        # tracked files only: caches and outputs under the repository are not the code
        modified = bool(_git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError) as exc:
        return {"commit": None, "why": f"not a git checkout here ({type(exc).__name__})"}
    return {"commit": commit, "modified": modified}


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True,
                          check=True, timeout=20).stdout.strip()


def code_version_text() -> str:
    """code_version() in one string, for run arguments: 'COMMIT', 'COMMIT+modified', or
    'unknown (...)'."""
    version = code_version()
    if version["commit"] is None:
        return f"unknown ({version['why']})"
    return version["commit"] + ("+modified" if version["modified"] else "")

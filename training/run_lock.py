"""One train.py per run folder: an exclusive lock on ``RUN/.train.lock`` for the whole run.

Without it a second run on the same ``--output`` went unnoticed until the first had written
a checkpoint (data preparation can take hours): the two then mixed their last.pt, best.pt and
log.jsonl, and a second ``--resume`` deleted the first one's checkpoint while it was being
saved (``checkpoint.remove_stale_temporaries``). ``--export_only`` takes no lock: exporting
from a run that is still training is allowed.

The lock is an ``flock`` on an open file, so the kernel drops it when its process ends, even
by kill -9: a dead run never blocks the next one. The file holds the holder's pid, for the
refusal to name.
"""
from __future__ import annotations

import fcntl
import os
from contextlib import contextmanager
from pathlib import Path

LOCK_NAME = ".train.lock"


class RunFolderBusy(ValueError):
    """Another process holds the run folder's lock."""


@contextmanager
def run_folder_lock(folder: str | Path):
    """Hold ``folder``'s lock (the folder is made if missing) while the block runs.

    Raises RunFolderBusy when another process holds it, OSError (one line) when nothing can be
    written there. A folder this call made and left holding only the lock file is removed
    again, so a run refused later on (bad data, a missing CAR-HyNet) leaves nothing behind.
    """
    folder = Path(folder)
    created = not folder.exists()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(folder / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise OSError(f"--output {folder}: cannot write there ({exc.strerror or exc})") from None
    locked = False
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunFolderBusy(f"--output {folder}: another train.py is running there"
                                f"{_holder(fd)}; wait for it to end, or pick another "
                                f"--output") from None
        locked = True
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        yield folder
    finally:
        # only the holder tidies up: a run refused a moment after the holder made the folder
        # must not take the holder's folder away
        if locked and created and _holds_only_the_lock(folder):
            (folder / LOCK_NAME).unlink(missing_ok=True)
            folder.rmdir()
        os.close(fd)                     # drops the lock


def _holder(fd: int) -> str:
    """' (pid N)' from the lock file, or '' when it does not say."""
    try:
        pid = os.pread(fd, 32, 0).decode().strip()
    except (OSError, UnicodeDecodeError):
        return ""
    return f" (pid {pid})" if pid.isdigit() else ""


def _holds_only_the_lock(folder: Path) -> bool:
    try:
        return [p.name for p in folder.iterdir()] == [LOCK_NAME]
    except OSError:
        return False

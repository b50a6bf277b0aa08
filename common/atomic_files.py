"""Writing files whole or not at all.

Each output goes to a temporary file beside its target and is renamed into place, so a failed
or interrupted run never leaves a half-written file (nor its temporary one). ``atomic_write``
takes a ``write(tmp_path)`` callable; ``npz_writer`` and ``csv_writer`` make the common ones.
"""
from __future__ import annotations

import csv
import io
import os
import tempfile
from pathlib import Path

import numpy as np


def _temp_beside(path: Path) -> str:
    """An empty temporary file in ``path``'s folder (made if missing), named after it."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(
            dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix
        )
    except (FileExistsError, NotADirectoryError) as exc:
        raise OSError(f"cannot write {path}: a parent of it is a file") from exc
    except OSError as exc:
        raise OSError(f"cannot write {path}: {exc.strerror or exc}") from exc
    os.close(fd)
    return tmp


def atomic_write(path: str | os.PathLike, write) -> None:
    """Call write(tmp_path) for a temporary file beside ``path``, then rename it into place."""
    atomic_write_together([(path, write)])


def atomic_write_together(outputs) -> None:
    """Write files that belong together (a video and its frame table, hloc's two h5 files).

    ``outputs``: (path, write) pairs; each write(tmp_path) fills a temporary file beside its
    path. The renames into place come only after every write has succeeded, so an error or
    Ctrl-C during any write changes none of the files: the set is never left out of step
    (but for the moment between two renames).
    """
    temps: list[tuple[str, Path]] = []
    try:
        for path, write in outputs:
            path = Path(path)
            temps.append((_temp_beside(path), path))
            try:
                write(temps[-1][0])
            except OSError as exc:
                if exc.filename is not None or str(path) in str(exc):
                    raise                                   # it names its file already
                # e.g. numpy's "135887 requested and 106496 written" on a full disk
                raise OSError(f"cannot write {path}: {exc.strerror or exc}") from exc
            os.chmod(temps[-1][0], 0o644)  # mkstemp makes 0600 files; outputs are ordinary files
        for _, path in temps:      # before any rename: a later one failing would split the set
            if path.is_dir():
                raise OSError(f"cannot write {path}: it is a folder")
        for tmp, path in temps:
            os.replace(tmp, path)
    except BaseException:
        for tmp, _ in temps:
            if os.path.exists(tmp):
                os.unlink(tmp)
        raise


def npz_writer(**arrays):
    """write(tmp) for atomic_write: an uncompressed .npz of ``arrays``."""
    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    return write


def csv_writer(fields, rows: list[dict]):
    """write(tmp) for atomic_write: ``rows`` (dicts; missing fields left blank) under a
    ``fields`` header."""
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=list(fields), restval="")
    writer.writeheader()
    writer.writerows(rows)
    return lambda tmp: Path(tmp).write_text(text.getvalue())


def save_npz(path: str | os.PathLike, **arrays) -> None:
    atomic_write(Path(path), npz_writer(**arrays))


def save_text(path: str | os.PathLike, text: str) -> None:
    """``text`` written whole or not at all."""
    atomic_write(Path(path), lambda tmp: Path(tmp).write_text(text))


def save_csv(path: str | os.PathLike, fields, rows: list[dict]) -> None:
    """``rows`` (dicts; missing fields left blank) under a ``fields`` header, written whole."""
    atomic_write(Path(path), csv_writer(fields, rows))

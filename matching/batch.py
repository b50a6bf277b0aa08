"""Match many image pairs listed in a file, one .npz per pair (like SuperGlue's match_pairs.py).

    python match.py --pairs pairs.txt --input_dir images/ --output_dir out/ [--pictures]

A pairs file has one pair per line: two image paths (relative to ``--input_dir``, default the
pairs file's folder), separated by white space. Further columns (SuperGlue's pair lists carry
rotations and intrinsics) are ignored, as are blank lines and lines starting with ``#``.

For each pair ``OUT/<stem0>_<stem1>_matches.npz`` holds what ``match.py --output`` writes, and
with ``--pictures`` ``OUT/<stem0>_<stem1>_matches.png`` shows the matches. A pair whose .npz
exists is skipped (rerun the same command to finish an interrupted batch; ``--overwrite`` redoes
it), unless --pictures asks for a picture it lacks. Each .npz records the matcher's settings
(``Matcher.settings``) and the two image files it was made from: a rerun with other settings,
or into a folder where an .npz of the same name holds another pair (the same file stems in
other folders), is refused before any work, since skipping would pass those results off as
this command's; a pair whose image changed since is matched again. A pair that fails (an
unreadable image, say) is reported in one line, any earlier output of it is removed, and the
batch goes on. ``OUT/matches.csv`` lists every pair with its counts or its error.
"""
from __future__ import annotations

import json
import time
import zipfile
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.atomic_files import save_csv, save_npz
from matching.cli import out_of_memory
from matching.io import ImageError, load_image, save_image
from matching.viz import draw_result

FEATURE_MEMORY = 8        # images whose features are kept: consecutive pairs often share one
CSV_FIELDS = ("image0", "image1", "output", "status", "keypoints0", "keypoints1", "matches",
              "inliers", "time_s", "error")


@dataclass(frozen=True)
class PairJob:
    image0: Path
    image1: Path
    stem: str                 # <stem0>_<stem1>: the output files' common name
    name0: str = ""           # the two paths as the pairs file writes them (hloc's image names)
    name1: str = ""

    @property
    def npz_name(self) -> str:
        return f"{self.stem}_matches.npz"

    def sources_json(self) -> str:
        """The two images as files: resolved path, size and modification time (recorded in
        the .npz, so that a rerun can tell its pair from another of the same stems)."""
        files = []
        for path in (self.image0, self.image1):
            try:
                stat = path.stat()
                files.append([str(path.resolve()), stat.st_size, stat.st_mtime_ns])
            except OSError:                  # it fails when read; nothing to compare
                files.append([str(path.resolve()), None, None])
        return json.dumps(files)

    @property
    def picture_name(self) -> str:
        return f"{self.stem}_matches.png"


@dataclass
class BatchSummary:
    matched: int = 0
    skipped: int = 0
    failed: int = 0     # pairs refused for their input (an unreadable image, ...)
    errors: int = 0     # pairs that raised anything else: a bug, which must not stop the rest
    rows: list = field(default_factory=list)
    image_sizes: dict = field(default_factory=dict)   # pairs-file name -> (W, H) of images read
    hloc_pairs: int | None = None                     # pairs written to the h5 files (--hloc)


def read_pairs_file(path: str | Path, input_dir: str | Path | None = None,
                    log=print) -> list[PairJob]:
    """The pairs of a pairs file; raises ValueError (one line) for an absent or binary file, a
    line with fewer than two columns, no pair at all, or two different pairs that would write
    the same output. A line that repeats an earlier pair is matched once, with a note."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"pairs file not found: {path}")
    try:                     # utf-8-sig: a byte-order mark (Windows Notepad) is not a path
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise ValueError(f"{path} is not a text pairs file (two image paths per line)") from None
    root = Path(input_dir) if input_dir is not None else path.parent
    jobs, seen = [], {}
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        columns = line.split()
        if len(columns) < 2:
            raise ValueError(f"{path}:{number}: expected two image paths, got {line.strip()!r}")
        image0, image1 = root / columns[0], root / columns[1]
        stem = f"{image0.stem}_{image1.stem}"
        if stem in seen:
            first, names = seen[stem]
            if names == tuple(columns[:2]):
                log(f"note: {path}:{number} repeats the pair of line {first}; matched once")
                continue
            raise ValueError(f"{path}:{number}: this pair writes {stem}_matches.npz, as line "
                             f"{first} does; rename one of the images")
        seen[stem] = (number, tuple(columns[:2]))
        jobs.append(PairJob(image0, image1, stem, columns[0], columns[1]))
    if not jobs:
        raise ValueError(f"{path} lists no pair")
    return jobs


class _FeatureMemory:
    """The last FEATURE_MEMORY images' features, by path: an image in many pairs is read and
    described once while it recurs."""

    def __init__(self, matcher, size: int = FEATURE_MEMORY):
        self.matcher, self.size, self.kept = matcher, size, OrderedDict()

    def get(self, path: Path, timings: dict, notices: list):
        key = path.resolve()
        if key in self.kept:
            self.kept.move_to_end(key)
            return self.kept[key]
        image = load_image(path)
        entry = (image, self.matcher.features(image, timings, notices, path.name))
        self.kept[key] = entry
        if len(self.kept) > self.size:
            self.kept.popitem(last=False)
        return entry


def match_batch(matcher, jobs: list[PairJob], output_dir: str | Path, pictures: bool = False,
                overwrite: bool = False, log=print, hloc: bool = False,
                picture_style: str = "inliers") -> BatchSummary:
    """Match every job with ``matcher`` (a matching.pipeline.Matcher), writing the outputs;
    with ``hloc`` also features.h5 and matches.h5 (matching/hloc_export.py); ``picture_style``
    as matching.viz.draw_result's."""
    out = Path(output_dir)
    settings = matcher.settings_json()
    finished = {} if overwrite else finished_pairs(jobs, out, settings, pictures)
    memory = _FeatureMemory(matcher)
    summary = BatchSummary()
    for i, job in enumerate(jobs, 1):
        npz = out / job.npz_name
        row = dict(image0=str(job.image0), image1=str(job.image1), output=str(npz))
        if job.stem in finished:
            summary.skipped += 1
            summary.rows.append(dict(row, status="exists", **finished[job.stem]))
            continue
        try:
            result, image0, image1, seconds = _match_one(matcher, memory, job)
        except Exception as exc:
            # a pair too large for the memory is refused like a bad input, not a bug
            refused = (isinstance(exc, (ImageError, ValueError, RuntimeError, OSError))
                       or out_of_memory(exc))
            summary.failed += refused
            summary.errors += not refused
            error = str(exc) if refused else f"{type(exc).__name__}: {exc}"
            summary.rows.append(dict(row, status="failed" if refused else "error", error=error))
            log(f"pair {i}/{len(jobs)} {job.image0.name} {job.image1.name}: error: {error}")
            # an earlier run's output of this pair would read as this run's (and --hloc's)
            for stale in (npz, out / job.picture_name):
                stale.unlink(missing_ok=True)
            continue
        if pictures:
            label = [f"{result.method.upper()}: {result.num_inliers} inliers / "
                     f"{result.num_matches} matches"]
            save_image(out / job.picture_name,
                       draw_result(result, image0, image1, label, picture_style))
        # The .npz last: a rerun skips a pair whose .npz exists, so it must mean "done" (an
        # interrupt between the two writes would otherwise leave a pair without its picture).
        save_npz(npz, **result.arrays(), settings=np.array(settings),
                 sources=np.array(job.sources_json()))
        summary.matched += 1
        for name, image in ((job.name0, image0), (job.name1, image1)):
            summary.image_sizes[name] = (image.shape[1], image.shape[0])
        summary.rows.append(dict(row, status="matched", keypoints0=len(result.keypoints0),
                                 keypoints1=len(result.keypoints1), matches=result.num_matches,
                                 inliers=result.num_inliers, time_s=f"{seconds:.3f}"))
        log(f"pair {i}/{len(jobs)} {job.image0.name} {job.image1.name}: "
            f"{result.num_matches} matches, {result.num_inliers} inliers")
    save_csv(out / "matches.csv", CSV_FIELDS, summary.rows)
    if hloc:
        from matching.hloc_export import write_hloc
        summary.hloc_pairs = write_hloc(jobs, out, summary.image_sizes)
    return summary


def finished_pairs(jobs: list[PairJob], out: Path, settings: str, pictures: bool) -> dict:
    """stem -> matches.csv counts of each pair whose .npz in ``out`` a rerun can keep: made with
    these ``settings`` (a JSON string) and, when ``pictures``, with its picture beside it.
    Raises ValueError (one line) when any .npz holds results of other settings."""
    finished, other, foreign = {}, [], []
    for job in jobs:
        npz = out / job.npz_name
        if not npz.is_file():
            continue
        try:
            with np.load(npz) as z:
                stored = str(z["settings"]) if "settings" in z.files else None
                sources = json.loads(str(z["sources"])) if "sources" in z.files else None
                counts = dict(keypoints0=len(z["keypoints0"]), keypoints1=len(z["keypoints1"]),
                              matches=int((z["matches"] >= 0).sum()),
                              inliers=int(np.asarray(z["inliers"]).sum()))
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise ValueError(f"{npz} is unreadable ({type(exc).__name__}): delete it, or redo "
                             f"the batch with --overwrite") from None
        now = json.loads(job.sources_json())
        if sources is not None and [f[0] for f in sources] != [f[0] for f in now]:
            foreign.append((npz, sources))       # another pair of the same file stems
        elif stored != settings:
            other.append((npz, stored))
        elif sources is not None and sources != now:
            continue                             # an image changed since: matched again
        elif not pictures or (out / job.picture_name).is_file():
            finished[job.stem] = counts
    if foreign:
        npz, sources = foreign[0]
        raise ValueError(f"{npz} holds the pair {sources[0][0]} {sources[1][0]}, another pair "
                         f"than this pairs file's of the same names: give another "
                         f"--output_dir, or --overwrite replaces it")
    if other:
        npz, stored = other[0]
        raise ValueError(f"{out} holds {len(other)} pair(s) matched with other settings "
                         f"({settings_change(stored, settings)}, in {npz.name}): --overwrite "
                         f"redoes them, or give another --output_dir")
    return finished


def settings_change(stored: str | None, now: str) -> str:
    """The settings that differ between two ``Matcher.settings_json`` strings, briefly."""
    if stored is None:
        return "its .npz records none"
    before, after = json.loads(stored), json.loads(now)
    changed = [f"{k} {before.get(k)} -> {after.get(k)}" for k in sorted({*before, *after})
               if before.get(k) != after.get(k)]
    return ", ".join(changed[:3]) + (", ..." if len(changed) > 3 else "")


def _match_one(matcher, memory: _FeatureMemory, job: PairJob):
    timings, notices = {}, []
    t0 = time.perf_counter()
    image0, f0 = memory.get(job.image0, timings, notices)
    image1, f1 = memory.get(job.image1, timings, notices)
    result = matcher.match_features(f0, f1, timings, notices)
    return result, image0, image1, time.perf_counter() - t0



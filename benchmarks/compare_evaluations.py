"""Is one evaluation better than another on the same pairs? Paired intervals from two runs.

    python benchmarks/compare_evaluations.py outputs/val_start outputs/val_bin --methods dgims gims
    python benchmarks/compare_evaluations.py runs/gims_gnn2/log.jsonl:0 runs/gims_gnn2/log.jsonl:300

Each of A and B is one of:
- an ``evaluate.py`` output folder (its ``per_pair.csv``), or a comma list of them, pooled and
  matched to the other side's folders by position (e.g. three warp seeds);
- a training validation's per-pair records, ``RUN/log.jsonl:STEP``, or a comma list of them on
  different pairs, pooled (e.g. a run's warp seeds 0-2 and the same checkpoint scored on seeds
  3-5 by ``weight_interpolation.py``). Scored under the method it validated (gims for AGC,
  dgims for Delaunay: the record's "graph", else the run's args.json) at each validation's
  chosen match threshold, unless ``--threshold T`` (both) or ``--threshold TA TB`` (A's,
  then B's: e.g. each at the threshold it picked on other pairs).

For the pairs both sides scored, it prints B minus A for AUC@5/10/25 (failures = infinite
error, as the report; under several ``--val_ransac_seeds`` the mean over those seeds, the pairs
resampled alike under every seed) and for the mean GT-correct matches, each with a 95 %
paired-bootstrap interval over the pairs (``evaluation.metrics.paired_auc_difference``; the
GT-correct interval resamples the per-pair differences the same way). An interval that holds 0
means the two runs cannot be told apart on these pairs. Two folders whose drawn pair lists
(``pairs_<set>_seed<N>.txt``) warp a pair of the same name differently (another ``--seed``)
are refused: their rows are not the same pairs.
"""
from __future__ import annotations

import csv
import functools
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from evaluation.metrics import paired_auc_difference  # noqa: E402
from matching.cli import OneLineErrorParser, at_least, check_ranges  # noqa: E402

THRESHOLDS = (5.0, 10.0, 25.0)
# matching.pipeline.METHODS, written out: importing it loads torch, seconds for four names
METHODS = ("ssn", "scn", "dgims", "gims")
COLUMNS = ("method", "pair", "corner_error", "failed", "correct", "error")  # of per_pair.csv


def read_pairs(folder: Path, method: str) -> dict[str, tuple[float, float]]:
    """{pair: (corner error or inf when failed, GT-correct)} of one method; error rows skipped.
    ValueError (one line naming the file) for a file that is not a whole per_pair.csv."""
    path = folder / "per_pair.csv"
    try:
        with open(path, newline="") as f:
            return _method_rows(csv.reader(f), path, method)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"{path}: unreadable ({exc})") from None


def _method_rows(reader, path: Path, method: str) -> dict[str, tuple[float, float]]:
    header = next(reader, [])
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise ValueError(f"{path}: not an evaluate.py per_pair.csv (no {', '.join(missing)} "
                         "column)")
    rows = {}
    for fields in reader:
        where = f"{path}:{reader.line_num}"
        if not fields:
            continue                                   # a blank line, as csv.DictReader
        if len(fields) != len(header):                 # e.g. a file cut in the middle of a row
            raise ValueError(f"{where}: {len(fields)} fields where the header has "
                             f"{len(header)} (a cut or garbled row)")
        row = dict(zip(header, fields))
        if row["method"] != method or row["error"]:
            continue
        if row["pair"] in rows:                        # which of the two would be scored?
            raise ValueError(f"{where}: {method} on {row['pair']} a second time")
        rows[row["pair"]] = _scores(row, where)
    return rows


def _scores(row: dict, where: str) -> tuple[float, float]:
    """(corner error or inf when failed, GT-correct) of one per_pair.csv row."""
    failed = row["failed"] == "True" or row["corner_error"] in ("", "nan", "inf")
    try:
        return float("inf") if failed else float(row["corner_error"]), float(row["correct"])
    except ValueError:
        raise ValueError(f"{where}: corner_error {row['corner_error']!r} or correct "
                         f"{row['correct']!r} is not a number") from None


def run_pair_list(folder: Path) -> Path | None:
    """The pair list an evaluate.py run drew and wrote into its folder (pairs_<set>_seed<N>.txt),
    or None: a set with a list or homographies of its own writes none. Of several (reruns
    into one folder under other seeds) it is the one summary.json names, else None."""
    found = sorted(folder.glob("pairs_*_seed*.txt"))
    if len(found) > 1:
        written = [Path(note.rpartition(" ")[2]).name for note in _summary_notes(folder)]
        found = [f for f in found if f.name in written]
    return found[0] if len(found) == 1 else None


def _summary_notes(folder: Path) -> list[str]:
    try:
        return [str(note) for note in json.loads((folder / "summary.json").read_text())["notes"]]
    except (OSError, ValueError, KeyError, TypeError):    # no summary, or not evaluate.py's
        return []


def pair_homographies(folder: Path) -> dict[str, np.ndarray] | None:
    """{pair: its (9,) H} from the pair list a run wrote (run_pair_list), None without one.
    It is read here rather than with evaluation.pairlists, which loads torch and OpenCV."""
    path = run_pair_list(folder)
    if path is None:
        return None
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: unreadable ({exc})") from None
    out = {}
    for number, line in enumerate(lines, start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        try:
            out[fields[0]] = np.array([float(v) for v in fields[1:]]).reshape(9)
        except ValueError:
            raise ValueError(f"{path}:{number}: not a 'name h00 ... h22' line") from None
    return out


def check_same_warps(folder_a: Path, folder_b: Path) -> None:
    """ValueError (one line) when two runs' pair lists warp a pair of the same name differently
    (drawn under another --seed): pairing their rows by name would pair different pairs. Runs
    without a pair list of their own are left to their names."""
    ha, hb = pair_homographies(folder_a), pair_homographies(folder_b)
    if ha is None or hb is None:
        return
    other = sorted(name for name in set(ha) & set(hb)
                   if not np.allclose(ha[name], hb[name], rtol=1e-9, atol=0))
    if other:
        raise ValueError(f"{folder_a} and {folder_b} are not the same pairs: {len(other)} of "
                         f"their names are warped by other homographies (e.g. {other[0]}; "
                         "pair lists drawn under another --seed?)")


def check_same_pairs(source_a: str, source_b: str) -> None:
    """check_same_warps on the folders of A and B that load_source pairs, position by position
    (validation logs name their pairs with the warp seed, so names suffice there)."""
    parts_a, parts_b = source_a.split(","), source_b.split(",")
    if all(Path(f).is_dir() for f in parts_a + parts_b):
        for folder_a, folder_b in zip(parts_a, parts_b):
            check_same_warps(Path(folder_a), Path(folder_b))


@functools.lru_cache(maxsize=None)    # main() asks once per method: parse each log once
def read_validation(source: str, threshold: float | None = None) -> tuple[str, dict]:
    """(method, {pair: (corner error or inf, GT-correct)}) of ``RUN/log.jsonl:STEP``'s
    validation; raises ValueError (one line) for a missing step or a log without records."""
    path, _, step = source.rpartition(":")
    log = Path(path)
    try:
        records = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    except ValueError as exc:                      # bad JSON or bytes that are not text
        raise ValueError(f"{log}: not a log of JSON lines ({exc})") from None
    found = [r for r in records if r.get("step") == int(step) and "validation" in r]
    if not found:
        raise ValueError(f"{log} has no validation at step {step}")
    record = found[-1]                    # a resumed run may have validated a step twice
    val, method = record["validation"], _method(log, record)
    if "per_pair" not in val:
        raise ValueError(f"{log} step {step}: no per-pair records (a run from before they "
                         "were logged); evaluate its checkpoint with evaluate.py instead")
    t = val["match_threshold"] if threshold is None else threshold
    key = f"t{t:g}"
    if key not in val["per_pair"]:
        raise ValueError(f"{log} step {step}: no threshold {t:g} (has "
                         + ", ".join(k[1:] for k in val["per_pair"] if k != "names") + ")")
    rows = val["per_pair"][key]
    names = val["per_pair"]["names"]
    if "corner_error_by_seed" in rows:
        # Validated under several RANSAC seeds (--val_ransac_seeds): each pair's errors under
        # every seed, and its mean GT-correct over them.
        errors = [tuple(_error(e) for e in per_seed) for per_seed in zip(
            *rows["corner_error_by_seed"])]
        correct = [float(np.mean(c)) for c in zip(*rows["correct_by_seed"])]
        return method, dict(zip(names, zip(errors, correct)))
    pairs = {name: (_error(e), float(c))
             for name, e, c in zip(names, rows["corner_error"], rows["correct"])}
    return method, pairs


def _error(e) -> float:
    return float("inf") if e is None else float(e)


def _method(log: Path, record: dict) -> str:
    """The matcher a validation scored: gims for AGC, dgims for Delaunay. The record's own
    "graph" (weight_interpolation.py writes one) comes first, else the run's args.json."""
    graph = record.get("graph")
    args_file = log.parent / "args.json"
    if graph is None and args_file.is_file():
        graph = json.loads(args_file.read_text()).get("graph")
    return "dgims" if graph == "delaunay" else "gims"


def load_source(source: str, method: str, threshold: float | None) -> dict:
    """{pair: (error, correct)} of one method from a folder, a comma list of folders (pairs
    named '<position in the list>/<pair>', so that e.g. three warp seeds pool) or a
    ``log.jsonl:STEP``, or a comma list of those on different pairs (pooled as they are)."""
    parts = source.split(",")
    if all(Path(f).is_dir() for f in parts):
        if len(parts) == 1:
            return read_pairs(Path(source), method)
        return {f"{i}/{pair}": row for i, folder in enumerate(parts)
                for pair, row in read_pairs(Path(folder), method).items()}
    pooled = {}
    for part in parts:
        logged_method, pairs = read_validation(part, threshold)
        if logged_method != method:
            continue
        # Validation pair names carry their warp seed ('3/<image>'), so the logs of other
        # seeds pool as they are; the same pair twice would be counted twice.
        twice = set(pooled) & set(pairs)
        if twice:
            raise ValueError(f"{part} repeats {len(twice)} pairs of the sources before it "
                             f"(e.g. {min(twice)}): pool validations of different pairs")
        pooled.update(pairs)
    return pooled


def is_source(source: str) -> bool:
    parts = source.split(",")
    if all(Path(f).is_dir() for f in parts):
        return all((Path(f) / "per_pair.csv").is_file() for f in parts)
    return all(_is_log_step(part) for part in parts)


def _is_log_step(source: str) -> bool:
    path, _, step = source.rpartition(":")
    return bool(path) and step.isdigit() and Path(path).is_file()


def compare(a: dict, b: dict, samples: int = 2000, seed: int = 0) -> dict:
    """B minus A on the pairs both hold: {'pairs', 'auc': [AUCDifference...], 'correct':
    (difference, low, high)}."""
    pairs = sorted(set(a) & set(b))
    # (n,) errors, or (S, n) where the pairs were verified under S RANSAC seeds
    err_a = np.array([a[p][0] for p in pairs], dtype=np.float64).T
    err_b = np.array([b[p][0] for p in pairs], dtype=np.float64).T
    if err_a.shape != err_b.shape:
        raise ValueError("A and B were verified under different numbers of RANSAC seeds "
                         f"({err_a.shape} against {err_b.shape} errors)")
    aucs = [paired_auc_difference(err_a, err_b, t, samples, seed) for t in THRESHOLDS]
    diff = np.array([b[p][1] - a[p][1] for p in pairs], dtype=np.float64)
    if diff.size == 0:
        return {"pairs": 0, "auc": aucs, "correct": (float("nan"),) * 3}
    rng = np.random.default_rng(seed)
    means = [diff[rng.integers(0, diff.size, diff.size)].mean() for _ in range(samples)]
    low, high = np.percentile(means, [2.5, 97.5])
    return {"pairs": len(pairs), "auc": aucs, "correct": (float(diff.mean()), low, high)}


def parse_args(argv=None):
    p = OneLineErrorParser(description=__doc__.split("\n")[0])
    p.add_argument("a", help="A (the baseline): an evaluate.py output folder, a comma list of "
                   "them (pooled, matched to B's by position) or RUN/log.jsonl:STEP (a comma "
                   "list of them on different pairs pools them)")
    p.add_argument("b", help="B: the same")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    p.add_argument("--threshold", type=float, nargs="+", metavar="T",
                   help="match threshold of the log.jsonl:STEP sources, or two: A's and B's "
                        "(default: each validation's chosen one)")
    p.add_argument("--samples", type=int, default=2000)
    args = p.parse_args(argv)
    if args.threshold and len(args.threshold) > 2:
        p.error("--threshold takes one value (both sources) or two (A's, then B's)")
    check_ranges(p, args, {"samples": at_least(1)})   # 0 resamples leave no interval
    return args


def load_sources(args) -> dict[str, tuple[dict, dict]]:
    """{method: (A's rows, B's rows)}; ValueError (one line) for a source that is not one, or
    two that are not the same pairs."""
    t_a, t_b = (None, None) if not args.threshold else \
        (args.threshold[0], args.threshold[-1])            # one value serves both sides
    for source in (args.a, args.b):
        if not is_source(source):
            raise ValueError(f"{source} is neither a folder with per_pair.csv nor a "
                             "RUN/log.jsonl:STEP")
    check_same_pairs(args.a, args.b)
    sources = {m: (load_source(args.a, m, t_a), load_source(args.b, m, t_b))
               for m in args.methods}
    for method, (a, b) in sources.items():
        if a and b and not set(a) & set(b):
            raise ValueError(f"{method}: A and B share no pair (A has e.g. {min(a)}, B "
                             f"{min(b)}): nothing to pair")
    return sources


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        sources = load_sources(args)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"B = {args.b}  minus  A = {args.a}  (95 % paired-bootstrap intervals, "
          f"{args.samples} resamples)")
    for method in args.methods:
        a, b = sources[method]
        if not (a and b):
            print(f"{method}: not in both runs")
            continue
        try:
            out = compare(a, b, args.samples)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        seeds = "" if np.ndim(next(iter(a.values()))[0]) == 0 else \
            f", mean over {len(next(iter(a.values()))[0])} RANSAC seeds"
        cells = [f"AUC@{d.threshold:g} {d.difference:+.2f} [{d.low:+.2f}, {d.high:+.2f}]"
                 for d in out["auc"]]
        c = out["correct"]
        print(f"{method} ({out['pairs']} pairs{seeds}): " + "  ".join(cells) +
              f"  GT-correct {c[0]:+.1f} [{c[1]:+.1f}, {c[2]:+.1f}]")
        only_a, only_b = len(set(a) - set(b)), len(set(b) - set(a))
        if only_a or only_b:
            # e.g. a pair that raised in one run: left out of both sides, which can favour it
            print(f"  note: {only_a} pair(s) only in A and {only_b} only in B are left out (a "
                  f"pair whose method raised, or --limit / another pair list)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

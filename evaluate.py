"""Rerun the paper's tables and figures with one evaluation protocol for every method.

    python evaluate.py --set samples --methods ssn --max_keypoints 1024    # offline, anywhere
    python evaluate.py --set coco-test --data_root /data --limit 100 --workers 2
    python evaluate.py --set oxford-affine --data_root /data --tables oxford,mn,pictures
    python evaluate.py --set samples --tables latency,cgm,params --limit 1

Sets: samples (scikit-image photographs, no data needed), coco-test, rgbd-indoor, rgbd-outdoor,
oxford-affine, graf, hpatches (glue-factory's 540 pairs at a short side of 480), heldout and
val (warps of the training folder's held-out / validation images). The data layout under
--data_root ($GIMS_DATA_ROOT) is described in evaluation/sets.py; a missing set stops with a
one-line message (exit code 2) that names what is missing, where to get it and where to put it.

Outputs in --output (default outputs/eval/<set>):
  auc.md/.csv/.json       Table "Pose Estimation with AUC" (+ AMN, GT-correct, paper side by side;
                          precision, matching score, median corner error)
  corner_error.png        cumulative corner-error curves (the AUC's curve)
  per_pair.csv            every method on every pair
  match_number.png        Fig. "Match Number" (per-pair counts, sorted)
  oxford.md/.csv/.json    Table "Valid Matching in Oxford-Affine" (oxford-affine, graf)
  latency.md/.csv/.json   Table "Latency" on one pair (each method in its own process)
  cgm.png, cgm.md/.csv    Fig. "Comparison of graph construction methods" (a)-(h)
  params.csv/.md/.png     parameter analysis over β, α, θ (GIMS, one pair)
  pictures/*.png          match pictures (RANSAC inliers as red lines; *__errors.png: every
                          match coloured by its error under the true H)
  summary.json            settings, methods run and skipped (with reasons), outputs
Predictions and per-image features are cached (evaluation/cache.py) under --cache_dir: a rerun
with the same settings only recomputes the metrics; any changed setting computes afresh.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import asdict, dataclass, field
from itertools import product
from pathlib import Path

os.environ.setdefault("DGLBACKEND", "pytorch")

from common.interrupt import sigterm_as_interrupt  # noqa: E402
from evaluation import figures, report  # noqa: E402
from evaluation.harness import (MethodSpec, Protocol, check_weights, find_pair,  # noqa: E402
                                load_networks, paired_differences, parse_grid,
                                read_prediction, resolve_methods, run_method, run_param_grid,
                                on_common_pairs, summarize)
from evaluation.latency import run_latency  # noqa: E402
from evaluation.sets import DATA_ROOT_ENV, SET_NAMES, EvalSet, PairSpec, resolve_set  # noqa: E402
from matching.cli import (DefaultsHelpFormatter, OneLineErrorParser, above,  # noqa: E402
                          at_least, check_folder_flags, check_ranges, report_errors,
                          up_to_cores)
from matching.flags import add_match_flags, check_match_flags, match_options  # noqa: E402
from matching.io import SIDE_RANGE, ImageError  # noqa: E402
from matching.pipeline import METHODS, MatchOptions, Matcher, check_agc_settings  # noqa: E402
from matching.ransac import (DEFAULT_ESTIMATOR, ESTIMATOR_LABELS, RANSAC_SEED,  # noqa: E402
                             RANSAC_THRESHOLD)
from models.reference_checkpoints import weights_lines  # noqa: E402
from models.weights import WeightsNotFoundError  # noqa: E402
from training.provenance import code_version  # noqa: E402

# Sets whose pairs are fixed (a dataset's own, or the samples drawn one per photograph).
FIXED_PAIR_SETS = ("samples", "oxford-affine", "graf", "hpatches")
TABLES = ("auc", "mn", "oxford", "latency", "cgm", "params", "pictures")
OXFORD_SETS = ("oxford-affine", "graf")
PREDICTION_TABLES = {"auc", "mn", "oxford", "pictures"}
# What those tables write (pictures/ holds one file per pair and method): all of it describes
# per_pair.csv's records, so a run that rewrites per_pair.csv removes the previous run's first.
PREDICTION_OUTPUTS = {"per_pair.csv", "auc.md", "auc.csv", "auc.json", "corner_error.png",
                      "match_number.png", "oxford.md", "oxford.csv", "oxford.json",
                      "summary.json"}


class UsageError(RuntimeError):
    """The run cannot do what was asked (for example every requested method lacks weights)."""


def _csv(kind):
    def parse(text: str):
        try:
            return [kind(v) for v in text.split(",") if v.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated {kind.__name__}s: {text!r}")
    return parse


def parse_args(argv=None) -> argparse.Namespace:
    p = OneLineErrorParser(description=__doc__.split("\n")[0],
                           formatter_class=DefaultsHelpFormatter)
    p.add_argument("--set", required=True, choices=SET_NAMES, help="evaluation set")
    p.add_argument("--data_root", default=os.environ.get(DATA_ROOT_ENV),
                   help=f"folder holding the data sets (default ${DATA_ROOT_ENV})")
    p.add_argument("--methods", type=_csv(str), help=f"comma list of {','.join(METHODS)} "
                   "(default: all; those without weights are reported as skipped)")
    p.add_argument("--limit", type=int, help="evaluate the first N pairs only")
    p.add_argument("--workers", type=int, default=1, help="processes over pairs (1: in process)")
    p.add_argument("--output", help="output folder (default outputs/eval/<set>)")
    p.add_argument("--cache_dir", help="prediction/feature cache (default outputs/eval/cache, "
                   "or <output>/cache when --output is given)")
    p.add_argument("--overwrite", action="store_true", help="recompute cached predictions")
    p.add_argument("--max_keypoints", type=int, default=10_000, help="SIFT keypoints per image")
    p.add_argument("--pairs", help="pair list file ('name h00 ... h22' lines) to use instead")
    p.add_argument("--num_pairs", type=int,
                   help="pairs to draw when a set has no pair list (default: the paper's count)")
    p.add_argument("--seed", type=int, default=0, help="seed for drawn pair lists")
    p.add_argument("--eval_size", type=int, nargs=2, default=(800, 600), metavar=("W", "H"),
                   help="size of synthetic pairs (the paper: 800 600)")
    p.add_argument("--tables", type=_csv(str), help=f"comma list of {','.join(TABLES)} or 'all' "
                   "(default auc,mn,pictures; oxford sets add oxford)")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"), help="device")
    g = p.add_argument_group("method settings")
    add_match_flags(g)
    g.add_argument("--ransac_seed", type=int, default=RANSAC_SEED,
                   help="0 (the protocol's): RANSAC fits the matches in their given order; S: "
                        "in an order shuffled with S (OpenCV's own generator has a fixed state), "
                        "which shows how much of a figure is RANSAC's luck")
    g = p.add_argument_group("protocol (changing these reuses the cached predictions)")
    g.add_argument("--thresholds", type=_csv(float), default=[5.0, 10.0, 25.0],
                   help="AUC thresholds in px")
    g.add_argument("--min_matches", type=int, default=12,
                   help="fewer matches is a failure (the reference's --min_matches)")
    g.add_argument("--correct_threshold", type=float, default=3.0,
                   help="GT-correct reprojection threshold (px)")
    g = p.add_argument_group("single-pair tables")
    g.add_argument("--pictures", type=int, default=3, help="match pictures for the first N pairs")
    g.add_argument("--picture_pairs", type=_csv(str), help="draw these pairs instead")
    g.add_argument("--latency_pair", help="pair for the latency table (default: the first)")
    g.add_argument("--latency_warmup", type=int, default=0, help="untimed runs first")
    g.add_argument("--latency_inprocess", action="store_true",
                   help="time in this process (memory is then not per method)")
    g.add_argument("--cgm_pair", help="pair whose image 0 the graph comparison uses")
    g.add_argument("--cgm_keypoints", type=int, default=2000, help="keypoints drawn in the figure")
    g.add_argument("--params_pair", help="pair for the parameter analysis (default: the first)")
    g.add_argument("--grid", choices=("coarse", "full"), default="coarse",
                   help="coarse: β{10,15,20,30} α{0,2,5,10} θ{0,3,7,10}; full: the paper's "
                   "21×11×11 integer grid")
    g.add_argument("--grid_beta", type=_csv(float), help="override the β values")
    g.add_argument("--grid_alpha", type=_csv(float), help="override the α values")
    g.add_argument("--grid_theta", type=_csv(int), help="override the θ values")
    p.add_argument("--no_progress", action="store_true", help="no progress bars")
    p.add_argument("--debug", action="store_true", help="show full tracebacks")
    p.add_argument("--keep_going", action="store_true",
                   help="tabulate even when some pairs raised an exception (they are listed as "
                        "errors and left out of every method's numbers); without it such a run "
                        "exits 1")
    args = p.parse_args(argv)
    _check(p, args)
    return args


def _check(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    if args.methods is not None:
        bad = [m for m in args.methods if m not in METHODS]
        if bad or not args.methods:
            p.error(f"--methods: unknown {', '.join(bad) or '(empty)'}; choose from "
                    f"{', '.join(METHODS)}")
        twice = sorted({m for m in args.methods if args.methods.count(m) > 1})
        if twice:
            p.error(f"--methods lists {', '.join(twice)} more than once")
    if args.tables is not None:
        if args.tables == ["all"]:
            args.tables = [t for t in TABLES if t != "oxford" or args.set in OXFORD_SETS]
        bad = [t for t in args.tables if t not in TABLES]
        if bad or not args.tables:
            p.error(f"--tables: unknown {', '.join(bad) or '(empty)'}; choose from "
                    f"{', '.join(TABLES)} or all")
        if "oxford" in args.tables and args.set not in OXFORD_SETS:
            p.error("--tables oxford needs --set oxford-affine or graf")
    else:
        args.tables = (["oxford"] if args.set in OXFORD_SETS else []) + ["auc", "mn", "pictures"]
    if not args.thresholds:
        p.error("--thresholds needs at least one value")
    if args.pairs and args.num_pairs:
        # (it used to cut a heldout/val list and be ignored for the dataset sets' lists)
        p.error("--num_pairs draws a pair list; a --pairs list is used whole (--limit N "
                "evaluates its first N)")
    if args.num_pairs and args.set in FIXED_PAIR_SETS:
        p.error(f"--num_pairs draws pairs (coco-test, rgbd-indoor, rgbd-outdoor, heldout, val); "
                f"--set {args.set} has its own (--limit N evaluates the first N)")
    check_ranges(p, args, RANGES, LIST_RANGES)
    check_match_flags(p, args)
    # A file where a folder goes is refused here, not later: --weights (every learned method
    # was "skipped"), --output (a bare Errno 17), --cache_dir (after every pair had run).
    check_folder_flags(p, args, ("weights", "output", "cache_dir"), written=("output",))
    if args.weights and not Path(args.weights).is_dir():
        p.error(f"--weights {args.weights}: no such folder (without it the learned methods "
                f"would be skipped and ssn would run alone)")
    grid = parse_grid(args.grid, args.grid_beta, args.grid_alpha, args.grid_theta)
    try:        # every grid point must be settings a Matcher accepts
        for beta, alpha, theta in product(grid["beta"], grid["alpha"], grid["theta"]):
            check_agc_settings(beta, alpha, theta)
    except ValueError as exc:
        p.error(f"--grid_beta/--grid_alpha/--grid_theta: {exc}")


# The numeric flags' ranges (matching.cli.check_ranges: one line, exit 2, NaN refused too).
RANGES = {"limit": at_least(1), "workers": up_to_cores(), "num_pairs": at_least(1),
          "cgm_keypoints": at_least(1), "max_keypoints": at_least(0), "pictures": at_least(0),
          "latency_warmup": at_least(0), "seed": at_least(0), "ransac_seed": at_least(0),
          "min_matches": at_least(0), "correct_threshold": above(0)}
LIST_RANGES = {"thresholds": above(0), "eval_size": SIDE_RANGE}


def _device(name: str) -> str:
    import torch
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return name


def _options(args, device: str) -> MatchOptions:
    return match_options(args, method="ssn", max_keypoints=args.max_keypoints, resize=None,
                         device=device, ransac_seed=args.ransac_seed)


@dataclass
class EvalRun:
    """One evaluate.py run, as every table writer reads it; the writers fill the last three."""

    args: argparse.Namespace
    options: MatchOptions          # the settings every method matches with
    cache: Path                    # --cache_dir: predictions and features (evaluation/cache.py)
    out: Path                      # --output
    eval_set: EvalSet
    pairs: list[PairSpec]          # eval_set's pairs, or the first --limit of them
    specs: list[MethodSpec]        # the methods that run
    skipped: dict[str, str]        # method -> why it does not run
    protocol: Protocol
    nets: dict | None              # in-process networks (main's ``nets``), else None
    device: str                    # "cpu" or "cuda"
    outputs: list[str] = field(default_factory=list)  # names written under out, in order
    tables: dict = field(default_factory=dict)        # table name -> its figures, for summary.json
    failures: list[str] = field(default_factory=list)  # one line per failed row (latency)


def main(argv=None, nets: dict | None = None) -> int:
    """CLI entry; ``nets`` ({"carhynet": module, "gnn": module}) runs in-process networks."""
    args = parse_args(argv)
    # timeout's or a scheduler's SIGTERM takes the Ctrl-C path: the worker pool is stopped
    # with the run (killed at once, the main process left its workers running, orphaned)
    sigterm_as_interrupt()
    return report_errors(lambda: run(args, nets), (UsageError, WeightsNotFoundError, ImageError),
                         debug=args.debug)


def run(args: argparse.Namespace, nets: dict | None = None) -> int:
    device = _device(args.device)
    out = Path(args.output or Path("outputs/eval") / args.set)
    cache = Path(args.cache_dir or (out / "cache" if args.output else "outputs/eval/cache"))
    options = _options(args, device)
    explicit = args.methods is not None
    specs, skipped = resolve_methods(args.methods or list(METHODS), args.weights, nets,
                                     args.trust_checkpoint)
    if explicit and skipped:
        reasons = "; ".join(f"{m}: {r}" for m, r in skipped.items())
        raise UsageError(f"requested method(s) cannot run ({reasons})")
    if not specs:
        reasons = "; ".join(f"{m}: {r}" for m, r in skipped.items())
        raise UsageError(f"none of the requested methods can run ({reasons})")
    # Each weight file is read once here: a bad one (or one that needs --trust_checkpoint)
    # stops the run with its one-line error before any pair, not as an error on every pair.
    loaded = check_weights(specs)
    # After the weights: a set that draws its pairs writes their list into `out`, which a
    # weight error would otherwise leave behind on its own.
    eval_set = resolve_set(args.set, args.data_root, args.seed, args.pairs, args.num_pairs,
                           tuple(args.eval_size), out)
    pairs = eval_set.pairs[:args.limit] if args.limit else eval_set.pairs
    _check_named_pairs(args, pairs)
    out.mkdir(parents=True, exist_ok=True)
    protocol = Protocol(tuple(args.thresholds), args.min_matches, args.correct_threshold)
    print(f"{args.set}: {eval_set.description}; {len(pairs)} pairs evaluated")
    for note in eval_set.notes:
        print(f"note: {note}")
    for m, reason in skipped.items():
        print(f"{m}: skipped ({reason})" + ("" if not explicit else " [requested]"))
    for line in weights_lines(*loaded, args.match_threshold, args.beta, args.alpha, args.theta):
        print(line)
    ctx = EvalRun(args=args, options=options, cache=cache, out=out, eval_set=eval_set,
                  pairs=pairs, specs=specs, skipped=skipped, protocol=protocol, nets=nets,
                  device=device)
    records = {}
    if PREDICTION_TABLES & set(args.tables):
        remove_previous_predictions(out)
        records = _predict(ctx)
    errored = [r for recs in records.values() for r in recs if r.error]
    if errored and not args.keep_going:
        first = errored[0]
        print(f"error: {len(errored)} pair(s) raised an exception (first: {first.method} on "
              f"{first.pair}: {first.error}; every one is in {out / 'per_pair.csv'}); no table "
              f"written. Fix the cause, or pass --keep_going to tabulate the other pairs",
              file=sys.stderr)
        return 1
    for table in args.tables:
        TABLE_WRITERS[table](ctx, records)
    _write_summary(ctx, records)
    print(f"wrote {len(ctx.outputs)} outputs to {out}")
    if ctx.failures:      # written into the tables too; the exit status says it as well
        more = f" (and {len(ctx.failures) - 1} more)" if len(ctx.failures) > 1 else ""
        print(f"error: {ctx.failures[0]}{more}", file=sys.stderr)
        return 2
    return 0


def remove_previous_predictions(out: Path) -> None:
    """Remove what an earlier run's prediction tables wrote into ``out`` (as its summary.json
    lists them, or by name without one): tables of other settings or methods left beside this
    run's per_pair.csv (or after a run that wrote no table) would read as this run's. The
    latency, cgm and params outputs do not derive from per_pair.csv and stay."""
    listed = set(PREDICTION_OUTPUTS)
    try:
        listed |= set(json.loads((out / "summary.json").read_text()).get("outputs", []))
    except (OSError, ValueError, AttributeError):
        pass                                          # none yet, or not one of ours
    for name in listed:
        path = out / name
        inside = path.resolve().is_relative_to(out.resolve())
        if inside and (name in PREDICTION_OUTPUTS or name.startswith("pictures/")) \
                and path.is_file():
            path.unlink()


def _check_named_pairs(args: argparse.Namespace, pairs: list) -> None:
    """Look up every pair a single-pair table names now: a typo would otherwise surface only
    after every method has run on every pair."""
    names = list(args.picture_pairs or [])
    names += [n for n in (args.latency_pair, args.cgm_pair, args.params_pair) if n]
    for name in names:
        find_pair(pairs, name)


def _predict(ctx: EvalRun) -> dict:
    records = {}
    args = ctx.args
    for spec in ctx.specs:
        recs = run_method(spec, ctx.pairs, ctx.options, ctx.cache, ctx.protocol,
                          args.workers, args.overwrite, progress=not args.no_progress)
        records[spec.name] = recs
        errors = [r for r in recs if r.error]
        print(f"{spec.name}: {len(recs)} pairs, {sum(r.cached for r in recs)} from the cache, "
              f"{sum(r.failed and not r.error for r in recs)} failed" +
              (f", {len(errors)} errors (first: {errors[0].pair}: {errors[0].error})"
               if errors else ""))
    report.per_pair_csv(records, ctx.out / "per_pair.csv")
    ctx.outputs.append("per_pair.csv")
    return records


def _auc(ctx: EvalRun, records: dict) -> None:
    records, left_out = on_common_pairs(records)
    summaries = {m: summarize(recs, ctx.protocol) for m, recs in records.items()}
    ctx.tables["auc"] = summaries
    differences = paired_differences(records, "ssn", ctx.protocol.thresholds[0])
    graphs = {m: records[m] for m in ("dgims", "gims") if m in records}
    agc = paired_differences(graphs, "dgims", ctx.protocol.thresholds[0]).get("gims")
    description = ctx.eval_set.description
    if len(ctx.pairs) < len(ctx.eval_set.pairs):
        description += f"; the first {len(ctx.pairs)} of its pairs (--limit)"
    if ctx.options.refit_px is not None:
        description += (f". Not the paper's protocol: after RANSAC, H refitted twice on its "
                        f"inliers within {ctx.options.refit_px:g} px of the estimate "
                        f"(--refit_px)")
    if ctx.options.refine:
        description += (". Not the paper's pipeline: matched points refined to sub-pixel fits "
                        "and RANSAC run again (--refine)")
    estimator = ESTIMATOR_LABELS[ctx.options.estimator]
    if ctx.options.estimator != DEFAULT_ESTIMATOR:
        description += (f". Not the paper's protocol: H estimated by {estimator} instead of "
                        f"RANSAC (--estimator)")
    if ctx.options.ransac_threshold != RANSAC_THRESHOLD:
        description += (f". Not the paper's protocol: inlier threshold "
                        f"{ctx.options.ransac_threshold:g} px instead of "
                        f"{RANSAC_THRESHOLD:g} (--ransac_threshold)")
    if ctx.options.ransac_seed != RANSAC_SEED:
        description += (f". RANSAC seeded with {ctx.options.ransac_seed} instead of the "
                        f"protocol's {RANSAC_SEED} (--ransac_seed)")
    if left_out:
        description += (f". {len(left_out)} pair(s) on which a method raised an exception "
                        f"(--keep_going; per_pair.csv) are left out of every method's figures, "
                        f"so all are compared on the same pairs")
    groups = {label: {m: summarize([r for r in recs if r.scene.startswith(prefix)],
                                   ctx.protocol) for m, recs in records.items()}
              for label, prefix in ctx.eval_set.scene_groups}
    print(report.auc_report(ctx.eval_set.name, description, summaries, ctx.skipped,
                            ctx.protocol, ctx.out, differences, agc_difference=agc,
                            groups=groups, estimator=estimator,
                            ransac_px=ctx.options.ransac_threshold))
    figures.plot_corner_errors(records, ctx.out / "corner_error.png",
                               f"Corner error — {ctx.eval_set.name} ({len(ctx.pairs)} pairs)",
                               ctx.protocol.thresholds)
    ctx.outputs += ["auc.md", "auc.csv", "auc.json", "corner_error.png"]


def _mn(ctx: EvalRun, records: dict) -> None:
    records, _ = on_common_pairs(records)     # the same pairs for every method (--keep_going)
    figures.plot_match_numbers(records, ctx.out / "match_number.png",
                               f"Match Number — {ctx.eval_set.name} ({len(ctx.pairs)} pairs)",
                               ctx.protocol.correct_threshold)
    ctx.outputs.append("match_number.png")


def _oxford(ctx: EvalRun, records: dict) -> None:
    records, _ = on_common_pairs(records)     # the same pairs for every method (--keep_going)
    print(report.oxford_report(records, ctx.skipped, ctx.out,
                               ctx.protocol.correct_threshold))
    ctx.outputs += ["oxford.md", "oxford.csv", "oxford.json"]


def _pictures(ctx: EvalRun, records: dict) -> None:
    args = ctx.args
    names = args.picture_pairs or [p.name for p in ctx.pairs[:args.pictures]]
    written = []
    for name in names:
        pair = find_pair(ctx.pairs, name)
        preds = {}
        for m, recs in records.items():
            rec = next(r for r in recs if r.pair == pair.name)
            z = read_prediction(rec)
            if z is not None:
                preds[m] = (rec, z)
        written += figures.draw_pair_pictures(pair, preds, ctx.out / "pictures")
    ctx.outputs += [str(p.relative_to(ctx.out)) for p in written]


def _latency(ctx: EvalRun, records: dict) -> None:
    args = ctx.args
    pair = find_pair(ctx.pairs, args.latency_pair)
    print(f"latency: {len(ctx.specs)} methods on {pair.name} "
          f"({'in process' if args.latency_inprocess else 'one process each'})")
    rows = run_latency(pair, ctx.specs, ctx.options, args.latency_warmup,
                       ctx.protocol.correct_threshold, args.latency_inprocess)
    ctx.tables["latency"] = rows
    ctx.failures += [f"the latency run of {r['method']} failed ({r['error']})"
                        for r in rows if "error" in r]
    print(report.latency_report(rows, pair.name, ctx.device, ctx.skipped, ctx.out,
                                ctx.protocol.correct_threshold))
    ctx.outputs += ["latency.md", "latency.csv", "latency.json"]


def _cgm(ctx: EvalRun, records: dict) -> None:
    args = ctx.args
    pair = find_pair(ctx.pairs, args.cgm_pair)
    image0 = pair.load().image0
    learned = [s for s in ctx.specs if s.carhynet_fingerprint]
    if not learned:
        learned, _ = resolve_methods(["scn"], args.weights, ctx.nets, args.trust_checkpoint)
    spec = learned[0] if learned else None
    method = "scn" if spec else "ssn"
    carhynet = load_networks(spec, ctx.device)[0] if spec else None
    opts = MatchOptions(method=method, max_keypoints=args.cgm_keypoints, device=ctx.device)
    feats = Matcher(opts, carhynet=carhynet).features(image0, {}, [], "image0")
    note = ("AGC on CAR-HyNet descriptors." if spec else
            "AGC on SIFT descriptors: CAR-HyNet weights are missing (the paper uses CAR-HyNet).")
    note += f" {len(feats.kpts)} strongest SIFT keypoints; β={args.beta:g}, α={args.alpha:g}, " \
            f"θ={args.theta}."
    panels = figures.compare_graphs(feats.kpts.xy, feats.descriptors, feats.kpts.size,
                                    feats.kpts.response, args.beta, args.alpha, args.theta)
    figures.draw_graph_comparison(image0, feats.kpts.xy, panels, ctx.out / "cgm.png")
    for p in panels:
        p.pop("graph")
    ctx.tables["cgm"] = dict(pair=pair.name, descriptors=method, panels=panels)
    print(report.cgm_report(panels, pair.name, note, ctx.out))
    ctx.outputs += ["cgm.png", "cgm.md", "cgm.csv"]


def _params(ctx: EvalRun, records: dict) -> None:
    args = ctx.args
    gims = [s for s in ctx.specs if s.name == "gims"]
    if not gims:
        gims, why = resolve_methods(["gims"], args.weights, ctx.nets,
                                    args.trust_checkpoint)
        if not gims:
            message = f"parameter analysis needs gims: {why['gims']}"
            if args.tables == ["params"]:
                raise UsageError(message)
            print(f"params: skipped ({message})")
            ctx.tables["params"] = dict(skipped=message)
            return
    pair = find_pair(ctx.pairs, args.params_pair)
    grid = parse_grid(args.grid, args.grid_beta, args.grid_alpha, args.grid_theta)
    rows = run_param_grid(gims[0], pair, ctx.options, grid, ctx.cache, ctx.protocol,
                          args.workers, args.overwrite, progress=not args.no_progress)
    ctx.tables["params"] = dict(pair=pair.name, grid=grid, settings=len(rows))
    print(report.params_report(rows, pair.name, ctx.out))
    figures.plot_param_grid(rows, ctx.out / "params.png",
                            title=f"GIMS parameter analysis — {pair.name}")
    ctx.outputs += ["params.csv", "params.md", "params.png"]


TABLE_WRITERS = {"auc": _auc, "mn": _mn, "oxford": _oxford, "pictures": _pictures,
                 "latency": _latency, "cgm": _cgm, "params": _params}


def _write_summary(ctx: EvalRun, records: dict) -> None:
    args = ctx.args
    summary = dict(set=ctx.eval_set.name, description=ctx.eval_set.description,
                   notes=ctx.eval_set.notes, pairs=len(ctx.pairs), device=ctx.device,
                   options=asdict(ctx.options), protocol=asdict(ctx.protocol),
                   methods={s.name: dict(weights=s.weights_fingerprint) for s in ctx.specs},
                   skipped=ctx.skipped, tables=ctx.tables, workers=args.workers,
                   cache=str(ctx.cache),
                   cached={m: sum(r.cached for r in recs) for m, recs in records.items()},
                   code=code_version(), outputs=ctx.outputs + ["summary.json"])
    report.write_json(ctx.out / "summary.json", summary)
    ctx.outputs.append("summary.json")


if __name__ == "__main__":
    sys.exit(main())

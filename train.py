"""Train CAR-HyNet or the GIMS matcher, on one process or one DDP process per device.

    python train.py --model carhynet --data ../shared/data/train-photos --output runs/carhynet
    python train.py --model gims --data DIR --carhynet_weights weights --gpus 0,1,2,3
    python train.py --data /data/coco --gpus 0,1,2,3          # the same: gims is the default
    python train.py --model gims --data DIR --procs 2          # CPU DDP with gloo

Images: a COCO root (train2017/), a flat folder or a list file. A seeded split keeps
``--heldout`` images out of training entirely (for evaluation) and ``--val`` images for the
periodic validation. Training pairs are made fresh at every visit (``--pairs online``, the
default) or read from a cache of fixed pairs (``--pairs cache``, built into ``--cache``, which
also holds CAR-HyNet's validation pairs).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from matching.cli import (AGC_RANGES, OneLineErrorParser, above, at_least, check_folder_flags,
                          check_ranges, one_line_warnings, typed_dests, up_to_cores)
from matching.io import SIDE_RANGE

os.environ.setdefault("DGLBACKEND", "pytorch")

DEFAULTS = {  # per model: the reference's optimiser for the matcher, HyNet-like for CAR-HyNet
    "carhynet": dict(lr=5e-3, weight_decay=1e-4, batch_size=512, schedule="cosine", warmup=100),
    "gims": dict(lr=1e-4, weight_decay=5e-4, batch_size=1, schedule="constant", warmup=1000),
}
# From the descriptor-preserving start (docs/DEVIATIONS.md M15): one Adam step at the reference's
# 1e-4 moves every zeroed residual gate by ~1e-4 in one sign, which shifts every descriptor the
# same way (the gates' inputs are post-ReLU) and took a pair's loss from 2.6 to 57; at 1e-5
# the loss goes down. No weight decay: it would pull the identity paths towards zero.
DESCRIPTOR_INIT_DEFAULTS = dict(lr=1e-5, weight_decay=0.0, warmup=100)


def parse_args(argv=None) -> argparse.Namespace:
    """The command's flags: parsed, completed (a resume's recorded ones, the model's defaults)
    and checked, each refusal one usage line before any work."""
    p = build_parser()
    args = p.parse_args(argv)
    typed = typed_dests(p, argv)
    run_flags = take_run_flags(p, args, typed) if args.resume else None
    resolve_defaults(p, args, typed)
    check_ranges(p, args, RANGES, LIST_RANGES)
    check_combinations(p, args, typed)
    if not args.data and not args.export_only and not (args.resume and run_flags is None):
        # (a --resume whose last.pt cannot be read is reported by main(), which names it)
        p.error("--data is required (an image folder, COCO root or list file)")
    return args


def build_parser() -> OneLineErrorParser:
    p = OneLineErrorParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", choices=sorted(DEFAULTS), default="gims",
                   help="gims (default): the GNN matcher, on the frozen CAR-HyNet of "
                        "--carhynet_weights; carhynet: the patch descriptor")
    p.add_argument("--data", help="image folder, COCO root or list file (required to train)")
    p.add_argument("--output", help="run folder (default runs/<model>)")
    p.add_argument("--cache", default="cache", help="folder for precomputed pairs")
    p.add_argument("--use_cache", nargs=2, metavar=("TRAIN_DIR", "VAL_DIR"),
                   help="train on these cache folders as they are (no building; files added "
                        "while training are picked up at the next epoch)")
    p.add_argument("--gpus", help="comma-separated GPU ids: one DDP process each (NCCL)")
    p.add_argument("--procs", type=int, default=1, help="CPU processes (gloo) without --gpus")
    p.add_argument("--threads", type=int, default=0,
                   help="torch threads per process (default: cores / processes); 1 avoids "
                        "oversubscription on a busy machine")
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--max_steps", type=int, default=0, help="stop after this many steps")
    p.add_argument("--limit", type=int, default=0, help="use only the first N training images")
    p.add_argument("--heldout", type=int, default=200)
    p.add_argument("--val", type=int, default=50)
    p.add_argument("--val_pairs", type=int, default=20,
                   help="pairs per validation (gims: per warp seed of --val_seeds)")
    p.add_argument("--val_seeds", type=int, nargs="+", default=[0], metavar="SEED",
                   help="gims: validate on the validation images under these warp seeds "
                        "(those of evaluate.py --set val --seed S)")
    p.add_argument("--split_seed", type=int, default=0)
    p.add_argument("--seed", type=int, default=10)
    p.add_argument("--resume", action="store_true", help="continue from <output>/last.pt")
    p.add_argument("--overwrite", action="store_true",
                   help="start over in an --output that holds a run: its checkpoints, log and "
                        "curves are deleted first (without it such a folder is refused)")
    p.add_argument("--init", help="start from these weights (a run's best.pt/last.pt, a "
                                  "weights/ file, or the authors' gims_minloss_L.pt / "
                                  "car_hynet.pth); optimiser and step start fresh")
    p.add_argument("--trust_checkpoint", action="store_true",
                   help="allow a full unpickle of an --init file, or of a resumed or exported "
                        "run's checkpoint, that the safe loader refuses (the authors' checkpoint "
                        "when it holds NumPy values; a run's own best.pt/last.pt load without "
                        "it; it can run code from the file: only for files you trust)")
    p.add_argument("--keypoint_normalization", choices=["center", "reference"],
                   help="gims: the position encoder's keypoint normalisation (default: "
                        "'reference' when --init is the authors' checkpoint, what the resumed "
                        "run used with --resume, else 'center')")
    p.add_argument("--optimizer", choices=["adam", "adam_fanin", "sgd"], default="adam",
                   help="adam (the reference); adam_fanin: lr / fan_in per conv/linear weight; "
                        "sgd: Nesterov momentum 0.9 (training/optim.py)")
    p.add_argument("--lr", type=float)
    p.add_argument("--group_lr", nargs="+", metavar="NAME=LR",
                   help="learning rate of one module (gims: sage, kenc, gnn, final_proj, "
                        "bin_score, or a submodule such as gnn.layers.17; the most specific "
                        "name wins); 0 freezes it. E.g. --group_lr bin_score=2e-2 sage=0 "
                        "kenc=0 gnn=0 final_proj=0 trains the dustbin score alone")
    p.add_argument("--weight_decay", type=float)
    p.add_argument("--batch_size", type=int, help="carhynet: positive pairs per step")
    p.add_argument("--pairs_per_batch", type=int, default=8, help="carhynet: images per step")
    p.add_argument("--schedule", choices=["constant", "cosine"])
    p.add_argument("--warmup", type=int, help="linear warm-up steps")
    p.add_argument("--bf16", action="store_true",
                   help="bfloat16 autocast (fast on CPUs with AMX/AVX512-BF16 and on GPUs)")
    p.add_argument("--clip_grad", type=float, default=10.0,
                   help="clip the gradient's norm to this (0: no clipping, as the reference)")
    p.add_argument("--accumulate", type=int, default=1, metavar="K",
                   help="average the gradients of K batches per optimiser step (gims: K pairs "
                        "per step; --max_steps, --warmup, --val_every count steps)")
    p.add_argument("--bn_frozen", action="store_true",
                   help="BatchNorm layers in eval mode while training: they normalise with their "
                        "running statistics, not the batch's, and keep them (fine-tuning a start)")
    p.add_argument("--ema", type=float, default=0.0, metavar="DECAY",
                   help="keep an exponential moving average of the weights (e.g. 0.998; 0: off, "
                        "the reference's default) and validate, keep and export it in their "
                        "place (training/ema.py)")
    p.add_argument("--ema_tau", type=float, default=0.0, metavar="STEPS",
                   help="--ema's warm-up ramp, decay*(1-exp(-updates/STEPS)) (yolov5's, the "
                        "reference's 4000); 0: none, the average begins at the start")
    p.add_argument("--margin", type=float, default=1.2, help="carhynet: HyNet margin")
    p.add_argument("--hynet_form", choices=("reference", "normalised"), default="reference",
                   help="carhynet: HyNet's loss as its code computes it (reference), or with "
                        "the hybrid similarity divided by alpha+2 (normalised: 4x the margin; "
                        "the form of the runs before session 47; models/hynet_loss.py)")
    p.add_argument("--positive_px", type=float, default=3.0,
                   help="radius (px) of a true correspondence in training: carhynet's positive "
                        "patch pairs (online pairs only), gims' matches (validation keeps 3 px)")
    p.add_argument("--pos_weight", type=float, metavar="W",
                   help="gims: weight of the loss's mean NLL over true matches (the "
                        "reference's train_params value, models/losses.py)")
    p.add_argument("--neg_weight", type=float, metavar="W",
                   help="gims: weight of the mean dustbin NLL over unmatched keypoints (the "
                        "reference's value; glue-factory's balance 0.5 is equal weights)")
    p.add_argument("--near_miss_weight", type=float, default=0.0, metavar="W",
                   help="gims: add W x the mean -log(1 - P_ij) over the partners between "
                        "--positive_px and --near_miss_px off, the imprecise matches "
                        "(models/losses.near_miss_nll; off by default)")
    p.add_argument("--near_miss_px", type=float, default=3.0, metavar="R",
                   help="gims: outer radius (px) of the imprecise partners")
    p.add_argument("--near_miss_target", choices=("pair", "dustbin"), default="pair",
                   help="gims: the near-miss term lowers P_ij of each imprecise pair ('pair', "
                        "-log(1 - P_ij)) or sends both ends to the dustbin ('dustbin', their "
                        "dustbin NLL)")
    p.add_argument("--shift_negatives", type=float, nargs=2, metavar=("LOW", "HIGH"),
                   help="carhynet, online pairs: also cut each partner's patch LOW-HIGH px off "
                        "the true projection, a near-duplicate the positive must beat "
                        "(models/hynet_loss.shift_loss; off by default)")
    p.add_argument("--shift_margin", type=float, default=0.1,
                   help="carhynet: hybrid-similarity margin of --shift_negatives")
    p.add_argument("--shift_weight", type=float, default=1.0,
                   help="carhynet: weight of the --shift_negatives term in the loss")
    p.add_argument("--match_weight", type=float, default=0.0,
                   help="carhynet, online pairs: add W x the assignment NLL of each whole pair "
                        "under the matcher's untrained start (log-Sinkhorn over 12.5 cos + "
                        "dustbin; models/hynet_loss.matching_loss); every keypoint of a pair is "
                        "described, and HyNet's loss takes all of its true pairs (--batch_size "
                        "is then unused). 0 (default): off")
    p.add_argument("--max_keypoints", type=int, default=1024, help="keypoints per image")
    p.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"),
                   help="training image size (default 640 480, as the paper)")
    p.add_argument("--graph", choices=["agc", "delaunay"], default="agc")
    p.add_argument("--beta", type=float, default=25.0, help="AGC radius (reference training: 25)")
    p.add_argument("--alpha", type=float, default=7.0, help="AGC percentile (reference training: 7)")
    p.add_argument("--theta", type=int, default=8, help="AGC min size (reference training: 8)")
    p.add_argument("--aggregator", choices=["mean", "gcn"], default="mean")
    p.add_argument("--match_threshold", type=float, default=0.2,
                   help="gims: the config's threshold until validation picks one (exported)")
    p.add_argument("--pairs", choices=["online", "cache"], default="online",
                   help="'online' makes a fresh pair (new homography and photometric change) "
                        "at every visit of a training image, in a worker process; 'cache' "
                        "trains on one fixed cached pair per image")
    p.add_argument("--pair_workers", type=int, default=1,
                   help="online pairs: 1 worker process makes them, 0 makes them inline")
    p.add_argument("--matcher_init", choices=["descriptor", "random"], default="descriptor",
                   help="gims from scratch: 'descriptor' starts as log-Sinkhorn over the "
                        "descriptors' cosine (docs/DEVIATIONS.md), 'random' as the reference")
    p.add_argument("--keypoint_inputs", choices=["xy", "xy_scale"], default="xy",
                   help="gims: what the position encoder reads, the paper's (x, y) or also each "
                        "keypoint's log2(SIFT size / 8 px) (docs/DEVIATIONS.md M19; online "
                        "pairs only); an (x, y) --init is widened, the new input column random")
    p.add_argument("--init_scale", type=float, default=None,
                   help="gims descriptor init: final projection scale s (scores (s^2/8) cos)")
    p.add_argument("--val_keypoints", type=int, default=0,
                   help="gims: keypoints per validation image (default --max_keypoints)")
    p.add_argument("--val_ransac_seeds", type=int, nargs="+", default=[0], metavar="SEED",
                   help="gims: verify each validation pair under these RANSAC seeds and score "
                        "the mean (default 0, the protocol's; the seed alone moves the start's "
                        "AUC@5 by 2 points: training/matcher_validation.py)")
    p.add_argument("--val_refine", action="store_true",
                   help="gims: score validation with the sub-pixel refinement of the matched "
                        "points (evaluate.py --refine), so best.pt is picked under it")
    p.add_argument("--carhynet_weights", default="weights", help="gims: folder with car_hynet.pt")
    p.add_argument("--no_photometric", action="store_true")
    p.add_argument("--perspective", type=float, default=0.0,
                   help="gims, online pairs: the training homography's perspective term "
                        "(default 0.0, the reference's training config; 0.0008 is the test "
                        "preset's, as validation and evaluation pairs have)")
    p.add_argument("--cache_workers", type=int, default=2)
    p.add_argument("--log_every", type=int, default=10)
    p.add_argument("--val_every", type=int, default=200)
    p.add_argument("--save_every", type=int, default=50)
    p.add_argument("--export", help="at the end, write the best model's weights into this folder")
    p.add_argument("--export_checkpoint", default="best.pt", metavar="NAME",
                   help="the run's checkpoint that --export writes (best.pt, last.pt, ...)")
    p.add_argument("--export_only", action="store_true",
                   help="write the best model of --output into --export now and stop (also "
                        "while that run is still training)")
    return p


def resolve_defaults(p: argparse.ArgumentParser, args: argparse.Namespace, typed: set[str]) -> None:
    """Fill in what depends on other flags: an --export_only run's model, the matcher's rates
    from its start (DESCRIPTOR_INIT_DEFAULTS), the model's DEFAULTS, --output, the loss
    weights."""
    if args.export_only and "model" not in typed:
        # the run's own model (--resume takes it with the other flags): the default, gims,
        # failed on a CAR-HyNet run as "not a gims training checkpoint"
        from training.checkpoint import recorded_args
        checkpoint = run_folder(args) / args.export_checkpoint
        recorded = recorded_args(checkpoint, args.trust_checkpoint) or {}
        args.model = recorded.get("model", args.model)
    if args.model == "gims" and descriptor_lineage(args):
        for key, value in DESCRIPTOR_INIT_DEFAULTS.items():
            if getattr(args, key) is None:
                setattr(args, key, value)
    for key, value in DEFAULTS[args.model].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    args.output = args.output or f"runs/{args.model}"
    if args.init_scale is None:
        from models.matcher_init import DEFAULT_SCALE
        args.init_scale = DEFAULT_SCALE
    from models.losses import resolve_loss_weights
    loss_tuned = bool({"pos_weight", "neg_weight"} & typed)
    if loss_tuned and args.model != "gims":
        p.error("--pos_weight and --neg_weight apply to --model gims only")
    try:
        args.pos_weight, args.neg_weight = resolve_loss_weights(args.pos_weight, args.neg_weight)
    except ValueError as exc:
        p.error(str(exc))


def check_combinations(p: argparse.ArgumentParser, args: argparse.Namespace,
                       typed: set[str]) -> None:
    """Refuse flags that do not go together (or with the model), after the range checks."""
    check_folder_flags(p, args, ("output", "cache", "export", "carhynet_weights"),
                       written=("output", "export"))
    check_objective_flags(p, args, typed)
    check_run_flags(p, args)


def check_objective_flags(p: argparse.ArgumentParser, args: argparse.Namespace,
                          typed: set[str]) -> None:
    """Refuse loss and training-pair flags that do not fit the model or each other."""
    if {"margin", "hynet_form"} & typed and args.model != "carhynet":
        p.error("--margin and --hynet_form apply to --model carhynet only")
    if args.accumulate < 1:
        p.error("--accumulate must be >= 1")
    if args.warmup < 0:
        p.error("--warmup must be >= 0")
    if not 0 <= args.ema < 1:
        p.error("--ema DECAY must be in [0, 1) (0 turns the average off)")
    if not args.ema_tau >= 0 or (args.ema_tau and not args.ema):
        p.error("--ema_tau must be >= 0 and needs --ema DECAY")
    if not args.positive_px > 0:
        p.error("--positive_px must be > 0")
    if (args.positive_px != p.get_default("positive_px") and args.model == "carhynet"
            and args.pairs != "online"):
        # Cached patch pairs were cut at 3 px; the matcher labels every pair when it loads it.
        p.error("--positive_px applies to --model carhynet with --pairs online only")
    if args.near_miss_weight < 0:
        p.error("--near_miss_weight must be >= 0")
    if not args.perspective >= 0:
        p.error("--perspective must be >= 0")
    if args.perspective and (args.model != "gims" or args.pairs != "online" or args.use_cache):
        # The fixed pair cache was drawn with the training preset when it was built.
        p.error("--perspective applies to --model gims with --pairs online only")
    if args.keypoint_inputs != "xy" and (args.model != "gims" or args.pairs != "online"):
        # The fixed pair cache stores no keypoint sizes.
        p.error("--keypoint_inputs xy_scale needs --model gims with --pairs online")
    if args.near_miss_target != "pair" and not args.near_miss_weight > 0:
        p.error("--near_miss_target needs --near_miss_weight W > 0")
    if args.near_miss_weight > 0:
        if args.model != "gims":
            p.error("--near_miss_weight applies to --model gims only")
        if not args.near_miss_px > args.positive_px:
            p.error(f"--near_miss_px ({args.near_miss_px:g}) must exceed --positive_px "
                    f"({args.positive_px:g}): the imprecise partners lie between the two")
    shift_tuned = any(getattr(args, k) != p.get_default(k) for k in ("shift_margin", "shift_weight"))
    if shift_tuned and args.shift_negatives is None:
        p.error("--shift_margin and --shift_weight need --shift_negatives LOW HIGH")
    if args.match_weight > 0:
        if not (args.model == "carhynet" and args.pairs == "online"):
            p.error("--match_weight applies to --model carhynet with --pairs online only")
        if args.shift_negatives is not None:
            p.error("--match_weight and --shift_negatives cannot be combined")
    if args.shift_negatives is not None:
        if not (args.model == "carhynet" and args.pairs == "online"):
            p.error("--shift_negatives applies to --model carhynet with --pairs online only")
        low, high = args.shift_negatives
        if not 0 < low <= high:
            p.error("--shift_negatives needs 0 < LOW <= HIGH (px)")
        if low <= args.positive_px:
            p.error(f"--shift_negatives LOW ({low:g} px) must exceed --positive_px "
                    f"({args.positive_px:g}): a shifted patch must be further off than a partner")


def check_run_flags(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse optimiser, validation, export and run-folder flags that do not go together."""
    from training.optim import parse_group_lrs
    try:
        parse_group_lrs(args.group_lr)
    except ValueError as exc:
        p.error(str(exc))
    if len(set(args.val_ransac_seeds)) != len(args.val_ransac_seeds):
        p.error("--val_ransac_seeds must not repeat a seed")
    if len(set(args.val_seeds)) != len(args.val_seeds):
        p.error("--val_seeds must not repeat a seed (a repeated warp is the same pairs again)")
    if args.export_only and not args.export:
        p.error("--export_only needs --export DIR")
    if (args.export and not args.export_only and args.val_every == 0
            and args.export_checkpoint == "best.pt"):
        p.error("--val_every 0 writes no best.pt for --export: validate, or give "
                "--export_checkpoint last.pt")
    if args.overwrite and (args.resume or args.export_only):
        p.error("--overwrite starts a run over: it goes with neither --resume nor --export_only")
    if args.epochs < 1 and not args.max_steps:
        p.error("--epochs must be >= 1 (or give --max_steps)")


def run_folder(args) -> Path:
    """--output, or the default runs/<model> (read before parse_args has settled it)."""
    return Path(args.output or f"runs/{args.model}")


def descriptor_lineage(args) -> bool:
    """Whether a matcher run starts from the descriptor-preserving start, whose optimiser
    defaults are DESCRIPTOR_INIT_DEFAULTS: from scratch with --matcher_init descriptor, or
    from an --init file of that lineage (the shipped weights/gims_matcher.pt is that start
    itself, and the reference's 1e-4 wrecks it: docs/DEVIATIONS.md M15)."""
    if not args.init:
        return args.matcher_init == "descriptor"
    if any(getattr(args, key) is None for key in DESCRIPTOR_INIT_DEFAULTS):
        from models.reference_checkpoints import continues_descriptor_start
        return continues_descriptor_start(args.init, args.trust_checkpoint)
    return False                                       # every rate flag given: nothing to set


# Flags that --resume takes from this command only: where the run is and what to do with it,
# and how this session runs it (devices, threads, precision, workers), which may change
# between sessions. Every other flag left out takes the value the run recorded, so
# `--output RUN --resume` continues RUN as it was started; one given is checked against the run
# (training/loop.py's check_same_*), and refused where it would change what the run optimises.
SESSION_FLAGS = frozenset({"output", "resume", "overwrite", "export", "export_checkpoint",
                           "export_only", "gpus", "procs", "threads", "bf16",
                           "trust_checkpoint", "cache_workers", "pair_workers"})


def take_run_flags(p: argparse.ArgumentParser, args, typed: set[str]) -> dict | None:
    """Set each flag the command left out (but SESSION_FLAGS) to what the resumed run's
    last.pt recorded; returns that record, or None when there is no readable last.pt (main()
    then says so)."""
    from training.checkpoint import recorded_args
    recorded = recorded_args(run_folder(args) / "last.pt", args.trust_checkpoint)
    if recorded is None:
        return None
    for action in p._actions:
        key = action.dest
        if key in typed or key in SESSION_FLAGS or key not in recorded:
            continue
        setattr(args, key, _as_parsed(action, recorded[key]))
    return recorded


def _as_parsed(action: argparse.Action, value):
    """A recorded plain value (training/checkpoint.plain_args: numbers, strings, lists of
    strings) as argparse would have parsed it for ``action``."""
    if value is None or action.type is None:
        return value
    if isinstance(value, list):
        return [action.type(v) for v in value]
    return action.type(value)


# Every numeric flag's valid range, checked before any data work or output folder is made:
# a value out of range stops with one line here, not with a traceback (or a running job)
# minutes later. Each test is a comparison that NaN fails, so NaN is refused too.
RANGES = {
    "procs": up_to_cores(), "threads": up_to_cores(least=0), "epochs": at_least(0),
    "max_steps": at_least(0), "limit": at_least(0), "heldout": at_least(0),
    "val": at_least(1), "val_pairs": at_least(1), "split_seed": at_least(0),
    "seed": at_least(0), "lr": at_least(0), "weight_decay": at_least(0),
    "batch_size": at_least(1), "pairs_per_batch": at_least(1), "clip_grad": at_least(0),
    "margin": above(0), "shift_margin": at_least(0), "shift_weight": at_least(0),
    "match_weight": at_least(0),
    "max_keypoints": at_least(0), "val_keypoints": at_least(0), **AGC_RANGES,
    "match_threshold": (lambda v: 0 <= v < 1, "in [0, 1)"),
    "pair_workers": (lambda v: v in (0, 1), "0 or 1"), "init_scale": above(0),
    "cache_workers": up_to_cores(), "log_every": at_least(1), "val_every": at_least(0),
    "save_every": at_least(1),
}
LIST_RANGES = {"val_seeds": at_least(0), "val_ransac_seeds": at_least(0),
               "size": SIDE_RANGE}


def prepare_data(args, resumed_split: str | None = None) -> tuple[Path, Path]:
    """Split the images and fill the caches; returns (train_dir, val_dir). ``resumed_split``:
    the split_digest a resumed run recorded, which the new split must equal."""
    from datasets.errors import DatasetError
    from datasets.pair_cache import build_cache
    from datasets.split import split_digest, split_images
    from datasets.images import is_readable, list_images
    listing = list_images(args.data)
    if listing.num_skipped:
        print(f"skipped {listing.num_skipped} unreadable image(s) in {args.data}")
    split = split_images(listing.paths, args.heldout, args.val, args.split_seed)
    if split["duplicates"]:
        copy, kept = split["duplicates"][0]
        print(f"note: {len(split['duplicates'])} repeated image(s) left out of the split, so "
              f"that no copy of a held-out image is trained on ({copy} repeats {kept})")
    # Header checks list a cut-off JPEG as readable: training skips one with a warning, but
    # validation stopped on it after the cache build (50 of the images are validation's).
    broken = [p for p in split["val"] if not is_readable(p, verify=True)]
    if broken:
        raise DatasetError(f"{len(broken)} validation image(s) of --data do not decode "
                           f"(first: {broken[0]}): replace or remove them (removing one changes "
                           f"the split)")
    args.split_digest = split_digest(split)
    if resumed_split not in (None, args.split_digest):
        raise ValueError(f"--resume: the images of --data {args.data} are not the ones the run "
                         f"split ({len(listing.paths)} readable now): the split would differ, "
                         f"and held-out images could be trained on; restore the folder, or "
                         f"start a new --output (e.g. with --init {args.output}/best.pt)")
    train = split["train"][: args.limit] if args.limit else split["train"]
    photometric = not args.no_photometric
    print(f"images: {len(train)} train, {len(split['val'])} val, {len(split['heldout'])} held out")
    common = dict(size=tuple(args.size), max_keypoints=args.max_keypoints, photometric=photometric,
                  workers=args.cache_workers)
    val_dir = train_dir = None
    if args.model == "carhynet":   # the matcher validates on evaluation-style pairs instead
        val_dir = build_cache(split["val"], Path(args.cache) / "val", seed=args.split_seed + 1,
                              **common)
    if args.pairs == "online":
        args.train_paths = [str(p) for p in train]    # pairs are made while training
    else:
        train_dir = build_cache(train, Path(args.cache) / "train", seed=args.split_seed, **common)
    return train_dir, val_dir


def check_used_cache(args) -> None:
    """Refuse a --use_cache training folder made under other settings, or from images that
    this run's split holds out: it was trained on as it was (96 keypoints at 160x120 under a
    400-keypoint run, whose description then re-stamped every file the grower had made), and
    one grown with --heldout 0 held train.py's validation images."""
    from datasets.errors import DatasetError
    from datasets.split import split_images
    from datasets.images import list_images
    folder = Path(args.use_cache[0])
    settings_file = folder / "settings.json"
    if not settings_file.is_file():
        raise DatasetError(f"--use_cache {folder}: no settings.json, so not a cache folder that "
                           f"train.py or datasets.grow_pair_cache made")
    made = json.loads(settings_file.read_text())
    asked = {"size": list(args.size), "max_keypoints": args.max_keypoints}
    other = [f"--{k} {' '.join(map(str, made[k])) if k == 'size' else made[k]}"
             for k in asked if k in made and made[k] != asked[k]]
    if other:
        raise DatasetError(f"--use_cache {folder}: its pairs were made with {', '.join(other)}; "
                           f"give the same, or train on a cache of this run's settings")
    from datasets.pair_cache import stale_pairs
    stale, _, _ = stale_pairs(folder, [Path(name) for name in made.get("images", [])])
    if stale:
        raise DatasetError(f"--use_cache {folder}: {len(stale)} of its images changed since "
                           f"their pairs were made (first: {made['images'][stale[0]]}); run "
                           f"datasets.grow_pair_cache on it again, which makes those pairs anew")
    if args.data:
        split = split_images(list_images(args.data).paths, args.heldout, args.val,
                             args.split_seed)
        kept_out = {os.path.realpath(p) for p in split["heldout"] + split["val"]}
        leaked = [name for name in made.get("images", []) if os.path.realpath(name) in kept_out]
        if leaked:
            raise DatasetError(f"--use_cache {folder}: {len(leaked)} of its images are held out "
                               f"or validation images of this run's split (first: {leaked[0]}); "
                               f"grow it with this run's --heldout/--val/--split_seed")


def worker(rank: int, world: int, device: str, args) -> None:
    import torch
    from training.loop import train
    if args.threads:
        torch.set_num_threads(args.threads)
    from training.tasks import TASKS
    task = TASKS[args.model](args, args.train_dir, args.val_dir)
    _, metrics = train(rank, world, device, args, task)
    if rank == 0 and args.export:
        export_best(args, task, metrics)


# The flags that say which model a run trained (its shapes, its initialisation's constraints,
# the CAR-HyNet it was fitted to): --export_only takes them from the run, not the command.
RUN_MODEL_FLAGS = ("aggregator", "keypoint_inputs", "matcher_init", "carhynet_weights")


def adopt_run_model_flags(args, recorded: dict) -> None:
    """Set ``args``' RUN_MODEL_FLAGS to the run's recorded values, with a note for each that
    the command gave otherwise: built from the command's defaults, a gcn run failed to load,
    and the export recorded the sha1 of another car_hynet.pt than the run's."""
    for key in RUN_MODEL_FLAGS:
        if key in recorded and hasattr(args, key) and str(getattr(args, key)) != str(recorded[key]):
            print(f"note: exporting with the run's --{key} {recorded[key]} (this command's: "
                  f"{getattr(args, key)})")
            setattr(args, key, recorded[key])


def export_best(args, task, metrics=None, ckpt: dict | None = None) -> None:
    """Write the run's --export_checkpoint (best.pt unless told; ``ckpt`` when already read)
    as a weight file into --export (fp16 for the matcher)."""
    from models.reference_checkpoints import apply_keypoint_normalization
    from models.weights import CARHYNET_FILE, GNN_MATCHER_FILE
    from training.checkpoint import load as load_checkpoint, model_state, plain_args
    path = Path(args.output) / args.export_checkpoint
    if ckpt is None:
        ckpt = load_checkpoint(path, args.model, args.trust_checkpoint)
    model = task.build_model()
    # With --ema the average is what validation scored (training/ema.py).
    model.load_state_dict(model_state(ckpt, path, average=True))
    apply_keypoint_normalization(model, args, ckpt.get("args"))   # e.g. the authors' convention
    name = CARHYNET_FILE if args.model == "carhynet" else GNN_MATCHER_FILE
    run_args = plain_args({k: v for k, v in ckpt.get("args", {}).items() if k != "train_paths"})
    meta = {"command": " ".join(sys.argv), "run_args": run_args, "step": ckpt["step"],
            "best_val_score": ckpt["best"],
            "checkpoint_entry": "ema" if ckpt.get("ema") is not None else "model"}
    if args.model == "gims" and run_args.get("carhynet_sha1"):
        meta["carhynet_sha1"] = run_args["carhynet_sha1"]     # the network it trained on
    validation = ckpt.get("validation") or {}
    if validation:
        meta["validation"] = {k: v for k, v in validation.items()
                              if k not in ("by_threshold", "per_pair")}
    if args.model == "gims" and "match_threshold" in validation:
        # The threshold validation picked travels with the weights (match.py's default).
        model.config.match_threshold = float(validation["match_threshold"])
    elif args.model == "gims":
        print(f"note: {args.export_checkpoint} holds no validation; the matcher keeps the match "
              f"threshold {model.config.match_threshold:g} (--match_threshold)")
    task.export(model, Path(args.export) / name, meta)
    print(f"exported {Path(args.export) / name} from {args.export_checkpoint} (step "
          f"{ckpt['step']}, the run's best val score {ckpt['best']:.4f})")
    if args.model == "carhynet":
        note = stale_matcher_note(Path(args.export))
        if note:
            print(note)


def stale_matcher_note(folder: Path) -> str | None:
    """A note when ``folder``'s gims_matcher.pt was fitted to another car_hynet.pt than the
    one just written there: they load together, and the matcher's scores belong to its own."""
    from models.weights import GNN_MATCHER_FILE, carhynet_sha1, load_checkpoint
    matcher = folder / GNN_MATCHER_FILE
    if not matcher.is_file():
        return None
    try:
        want = (load_checkpoint(matcher).get("meta") or {}).get("carhynet_sha1")
    except (ValueError, OSError, AttributeError):    # not this project's matcher file
        return None
    if want and want != carhynet_sha1(folder):
        return (f"note: {matcher} was trained on another CAR-HyNet ({want[:12]}): retrain it "
                f"on this one (train.py --model gims), or loading the two together warns")
    return None


RUN_FILES = ("last.pt", "best.pt", "log.jsonl", "curves.png")   # what a run writes and reads back


def check_fresh_output(out: Path, overwrite: bool) -> None:
    """A run folder that holds a run is refused, unless ``overwrite`` deletes that run's files:
    starting in it would replace its checkpoints and append to its log, whose curves would then
    splice the two runs together."""
    from training.checkpoint import CheckpointError
    held = [out / name for name in RUN_FILES if (out / name).is_file()]
    if held and not overwrite:
        # a run that stopped before its first checkpoint cannot be continued
        how = "continue it with --resume, or " if (out / "last.pt").is_file() else ""
        raise CheckpointError(f"{out} holds a run ({', '.join(p.name for p in held)}): "
                              f"{how}start over with --overwrite")
    for path in held:
        path.unlink()


def _one_line_errors() -> tuple[type[BaseException], ...]:
    """The errors train.py reports in one line (also when a DDP process raises them)."""
    from datasets.errors import DatasetError
    from models.weights import WeightsNotFoundError
    from training.checkpoint import CheckpointError
    from training.distributed import DeviceError
    from training.loop import NonFiniteError
    # OSError: a path that cannot be written or read (its message names it).
    return (DatasetError, CheckpointError, DeviceError, WeightsNotFoundError, ValueError,
            NonFiniteError, OSError)


def main(argv=None) -> int:
    args = parse_args(argv)
    one_line_warnings()
    from common.interrupt import sigterm_as_interrupt
    sigterm_as_interrupt()
    one_line_errors = _one_line_errors()
    from training.distributed import bf16_warning, parse_devices
    try:
        if args.export_only:
            from training.checkpoint import load as load_checkpoint
            from training.tasks import TASKS
            ckpt = load_checkpoint(Path(args.output) / args.export_checkpoint, args.model,
                                   args.trust_checkpoint)
            adopt_run_model_flags(args, ckpt.get("args") or {})
            export_best(args, TASKS[args.model](args), ckpt=ckpt)
            return 0
        devices = parse_devices(args.gpus, args.procs)
        warning = bf16_warning(devices, args.bf16)
        if warning:
            print(warning, file=sys.stderr)
        from training.run_lock import run_folder_lock
        with run_folder_lock(args.output):     # one train.py per run folder
            start_run(args, devices, one_line_errors)
    except one_line_errors as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        print(interrupted_message(exc, Path(args.output) if args.output else None),
              file=sys.stderr)
        return 130
    return 0


def start_run(args, devices: list, one_line_errors: tuple) -> None:
    """Check the run folder and the inputs, prepare the data, and launch the training
    processes (train.py's main, under the run folder's lock)."""
    from training.checkpoint import CheckpointError
    from training.distributed import launch
    resumed_split = None     # a run that recorded no split (older runs) is not checked
    resumed_carhynet = None  # nor one that recorded no CAR-HyNet
    if args.resume and not (Path(args.output) / "last.pt").is_file():
        raise CheckpointError(f"--resume: no checkpoint at {Path(args.output) / 'last.pt'}")
    if not args.resume:
        check_fresh_output(Path(args.output), args.overwrite)
    if args.init and not args.resume:
        # Read and convert --init once before any data work: a bad or untrusted file
        # stops here with one line; this also settles --keypoint_normalization.
        from models.reference_checkpoints import load_init_weights
        from training.tasks import TASKS
        print(load_init_weights(TASKS[args.model](args).build_model(), args.init,
                                args.model, args))
    if args.resume:
        # Read last.pt now: a broken one, or a flag the run cannot take, stops here, before
        # any data work and before args.json is rewritten.
        from training.checkpoint import load as load_checkpoint
        from training.loop import check_resume_flags
        ckpt = load_checkpoint(Path(args.output) / "last.pt", args.model,
                               args.trust_checkpoint)
        check_resume_flags(args, ckpt.get("args"))
        recorded = ckpt.get("args") or {}
        del ckpt                                 # the weights: the loop reads them again
        resumed_split = recorded.get("split_digest")
        resumed_carhynet = recorded.get("carhynet_sha1")
        note = world_change_note(recorded, len(devices))
        if note:
            print(note)
    if args.model == "gims":
        args.carhynet_sha1 = trained_carhynet(args, resumed_carhynet)
    if args.use_cache:
        check_used_cache(args)
        args.train_dir, args.val_dir = (Path(d) for d in args.use_cache)
        args.pairs = "cache"
    else:
        args.train_dir, args.val_dir = prepare_data(args, resumed_split)
    from training.tasks import TASKS
    task = TASKS[args.model](args, args.train_dir, args.val_dir)  # a cache without pairs stops here
    if args.model == "gims":
        task.prepare(devices[0])
    from training.provenance import code_version_text
    args.code_version = code_version_text()    # this session's code, in every checkpoint
    Path(args.output).mkdir(parents=True, exist_ok=True)
    (Path(args.output) / "args.json").write_text(json.dumps(
        {k: str(v) for k, v in vars(args).items()}, indent=1))
    launch(worker, devices, args, expected=one_line_errors)


def trained_carhynet(args, resumed: str | None) -> str:
    """sha1 of the --carhynet_weights car_hynet.pt the matcher trains on, recorded with the
    run (the export names it, not whatever file is there at export time); a resume on another
    one is refused: its pairs and validation would be another network's descriptors."""
    from datasets.pair_cache import carhynet_fingerprint
    from models.weights import CARHYNET_FILE, carhynet_sha1
    carhynet_fingerprint(args.carhynet_weights)     # a missing file stops here, in one line
    now = carhynet_sha1(args.carhynet_weights)
    if resumed not in (None, now):
        raise ValueError(f"--resume: {Path(args.carhynet_weights) / CARHYNET_FILE} is not the "
                         f"CAR-HyNet the run trained on ({resumed[:12]}, now {now[:12]}): "
                         f"restore it or pass --carhynet_weights its folder, or start a new "
                         f"--output with --init {args.output}/best.pt")
    return now


def world_change_note(recorded: dict, world: int) -> str | None:
    """A note when a resume runs on another number of processes than the run did: each
    process's share of the epoch is cut anew, so the run continues but no longer equals an
    uninterrupted one (and --gpus/--procs are the session's to choose, not refused)."""
    from training.loop import recorded_world
    before = recorded_world(recorded)
    if before == world:
        return None
    return (f"note: the run trained on {before} process(es), this resume on {world}: the rest "
            f"of the epoch is shared out anew, so the run will not equal an uninterrupted one")


def interrupted_message(exc: KeyboardInterrupt, out: Path | None) -> str:
    """What a Ctrl-C left: the step it saved, or the checkpoint there is, or none."""
    from common.interrupt import StoppedAtStep
    if isinstance(exc, StoppedAtStep):
        return f"interrupted: step {exc.step} is saved in {exc.path}; continue with --resume"
    if out is not None and (out / "last.pt").is_file():
        return (f"interrupted; continue with --resume (from {out / 'last.pt'}, saved every "
                f"--save_every steps)")
    return "interrupted before the run saved a step: start it again (with --overwrite)"


if __name__ == "__main__":
    sys.exit(main())

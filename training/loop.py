"""The training loop every task shares: DDP, schedule, checkpoints, logs, validation.

One step is one optimiser update. With ``--accumulate K`` it averages the gradients of K
batches (K pairs for the matcher, whose batch is one pair); DDP then synchronises once per step.

Files in ``args.output``:
    last.pt      full state (model, optimiser, schedule, step, epoch, position in the epoch, RNG,
                 best score), atomic
    best.pt      the model with the best validation score so far (same format)
                 With ``--ema``, both also hold the weight average under 'ema' (training/ema.py):
                 it is what validation scores and what export, --init and the loaders take.
    log.jsonl    one JSON line per logged step / validation
    curves.png   the loss and validation curves, redrawn at each validation (training/curves.py)
    args.json    the arguments of the run (written by train.py's start_run, not here)
"""
from __future__ import annotations

import json
import math
import time
from contextlib import nullcontext
from pathlib import Path

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel as DDP
from tqdm import tqdm

from common.interrupt import StopRequest, StoppedAtStep
from models.weights import atomic_torch_save
from training import checkpoint
from training.ema import WeightAverage
from training.distributed import all_reduce_mean, is_main
from training.optim import freeze_batchnorm, make_optimizer, make_scheduler, parse_group_lrs


def _state(model, opt, sched, step, total, epoch, best, args, task, drawn: int,
           average: WeightAverage | None = None) -> dict:
    """``drawn``: batches of ``epoch`` already trained on, where a resumed run continues;
    ``total``: the run's length in steps, which a resume keeps (see ``total_steps``)."""
    state = {"model_name": task.model_name, "model": model.state_dict(),
             "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "step": step,
             "total_steps": total, "epoch": epoch, "batch_in_epoch": drawn, "best": best,
             "rng": checkpoint.rng_state(), "args": checkpoint.plain_args(vars(args))}
    if average is not None:
        state.update(average.state())
    return state


def make_average(args, model, ckpt: dict) -> WeightAverage | None:
    """The weight average of ``--ema DECAY`` (none at 0), resumed from ``ckpt`` when it has one."""
    decay = float(getattr(args, "ema", 0.0) or 0.0)
    if decay <= 0:
        return None
    average = WeightAverage(model, decay, float(getattr(args, "ema_tau", 0.0) or 0.0))
    if args.resume:
        average.load(ckpt, model)
    return average


class Logger:
    """Appends one JSON record per line to log.jsonl (rank 0 only)."""

    def __init__(self, path: Path, enabled: bool):
        self.path, self.enabled = path, enabled
        if enabled:
            drop_cut_last_line(path)

    def write(self, **record) -> None:
        if self.enabled:
            with open(self.path, "a") as f:
                f.write(json.dumps(record) + "\n")


def drop_cut_last_line(path: Path) -> None:
    """Cut a last line that lacks its newline (a run killed, or out of disk, mid-record) off
    the log: the next record was glued onto it, and every later read of the log (curves.png,
    benchmarks/compare_evaluations.py) stopped at the line that was neither."""
    try:
        with open(path, "rb+") as f:
            size = f.seek(0, 2)                   # from the end
            if size == 0:
                return
            f.seek(size - 1)
            if f.read(1) == b"\n":
                return
            f.seek(0)
            f.truncate(f.read().rfind(b"\n") + 1)
    except FileNotFoundError:
        pass


def accumulation(args) -> int:
    """--accumulate (train.py checks K >= 1; argument sets built elsewhere may lack it)."""
    return int(getattr(args, "accumulate", 1))


def steps_per_epoch(task, world: int, accumulate: int) -> int:
    """Optimiser steps in one epoch: the task's batches per rank, ``accumulate`` per step (the
    last batches of an epoch that do not fill a step are left out)."""
    return max(1, task.steps_per_epoch(world) // accumulate)


def total_steps(args, task, world: int, resumed: dict | None = None) -> int:
    """--max_steps, else the length the resumed checkpoint recorded for the same --epochs, else
    --epochs of the data now (also for checkpoints from before the length was stored).

    The epoch count is turned into steps once, when the run begins: a pair cache that
    datasets.grow_pair_cache fills meanwhile makes later epochs longer, and recounting would
    move the schedule's end (and the learning rate) under a resumed run. A run on a growing
    cache therefore trains that many steps, not that many epochs (``_note_growth`` says so).
    """
    if args.max_steps:
        return args.max_steps
    resumed = resumed or {}
    recorded = resumed.get("args") or {}
    if (resumed.get("total_steps") and str(recorded.get("epochs")) == str(args.epochs)
            and str(recorded.get("max_steps")) in ("None", "0")):
        return int(resumed["total_steps"])
    return args.epochs * steps_per_epoch(task, world, accumulation(args))


def train(rank: int, world: int, device: str, args, task):
    """Run (or resume) training; returns (model, last validation metrics on the main process).

    The first Ctrl-C stops the run after its step and saves it (common/interrupt.py:
    StoppedAtStep); DDP processes agree on the step (``_stop_agreed``), so that they stop
    together and the first one's save holds the weights they all have.
    """
    with StopRequest(announce=is_main(rank)) as stop:
        return _train(rank, world, device, args, task, stop)


def _stop_agreed(stop: StopRequest, world: int, device: str) -> bool:
    """Has any process been asked to stop? One scalar all-reduce a step under DDP: a signal
    reaches the processes at different points, and one that stopped alone would leave the
    others waiting in the next step's gradient all-reduce."""
    if world == 1:
        return stop.requested
    flag = torch.tensor([1.0 if stop.requested else 0.0], device=device)
    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    return bool(flag.item())


def _train(rank: int, world: int, device: str, args, task, stop: StopRequest):
    out = Path(args.output)
    main = is_main(rank)
    if main:
        for path in checkpoint.remove_stale_temporaries(out):
            tqdm.write(f"note: removed {path.name}, a checkpoint save that did not finish")
    torch.manual_seed(args.seed + rank)
    model = task.build_model().to(device)
    opt = make_optimizer(model, args.lr, args.weight_decay, getattr(args, "optimizer", "adam"),
                         parse_group_lrs(getattr(args, "group_lr", None)))
    trust = getattr(args, "trust_checkpoint", False)
    ckpt = checkpoint.load(out / "last.pt", task.model_name, trust) if args.resume else {}
    total = total_steps(args, task, world, ckpt)
    sched = make_scheduler(opt, args.warmup, total, args.schedule)
    step, epoch, best, drawn, recorded = _starting_point(model, opt, sched, args, task, ckpt,
                                                         out, world)
    # The matcher's keypoint normalisation: --keypoint_normalization, else what --init's source
    # (the authors': 'reference') or the resumed run used; it is recorded with the run's args.
    from models.reference_checkpoints import apply_keypoint_normalization
    apply_keypoint_normalization(model, args, recorded)
    average = make_average(args, model, ckpt)
    model.train()
    ddp = DDP(model) if world > 1 else model
    log = Logger(out / "log.jsonl", main)
    if main and step >= total:
        tqdm.write(f"note: the run is at step {step}, and its length is {total} steps "
                   f"(--max_steps / --epochs): nothing to train")
    bar = tqdm(total=total, initial=step, disable=not main, desc=task.model_name,
               dynamic_ncols=True)
    # closed however the loop ends, so that a message after it (an interrupt, an error)
    # starts on its own line rather than after the bar
    try:
        metrics: dict = {}
        k = accumulation(args)
        nonfinite = 0       # consecutive steps skipped for a non-finite loss or gradient
        t_last = time.perf_counter()
        if step == 0 and args.val_every:
            # The starting point is a candidate too: training never ships worse than its start.
            metrics, best = _validate(model, task, device, main, step, best, log, out,
                                      (opt, sched, total, epoch, args, drawn, average), world)
        if _stop_agreed(stop, world, device):
            raise KeyboardInterrupt       # during the start's validation: no step to save
        while step < total:
            # Every rank gets as many batches as the others (the task's shards), so the ranks step
            # together; an epoch's last batches that do not fill a step are skipped.
            step_before = step if drawn == 0 else None
            for group in _groups(task.batches(epoch, rank, world, start=drawn), k):
                if main and drawn == 0 and not args.max_steps:
                    _note_growth(task, world, k, total, epoch)   # the epoch's listing is made now
                loss_value, scalars = _accumulated_step(ddp, model, opt, task, group, device,
                                                        args, world)
                nonfinite = nonfinite + 1 if scalars.get("skipped_nonfinite") else 0
                if average is not None and not nonfinite:
                    average.update(model)
                if nonfinite:
                    _check_nonfinite(nonfinite, step + 1, main)
                sched.step()
                step += 1
                drawn += k
                if main:
                    now = time.perf_counter()
                    bar.set_postfix(loss=f"{loss_value:.3f}", s_per_step=f"{now - t_last:.2f}")
                    t_last = now
                    bar.update(1)
                    if step % args.log_every == 0 or step == total:
                        log.write(step=step, epoch=epoch, loss=loss_value,
                                  lr=sched.get_last_lr()[0], **scalars)
                if args.val_every and (step % args.val_every == 0 or step == total):
                    metrics, best = _validate(model, task, device, main, step, best, log, out,
                                              (opt, sched, total, epoch, args, drawn, average), world)
                stopping = _stop_agreed(stop, world, device)
                if main and (step % args.save_every == 0 or step == total or stopping):
                    atomic_torch_save(
                        _state(model, opt, sched, step, total, epoch, best, args, task, drawn,
                               average),
                        out / "last.pt")
                if stopping and step < total:     # at the end the run is simply done
                    raise StoppedAtStep(step, out / "last.pt")
                if step >= total:
                    break
            else:
                if step == step_before:     # a whole epoch without a step would loop for ever
                    raise _epoch_too_short(args, task, k, world)
                epoch += 1
                drawn = 0
                continue
            break
    finally:
        bar.close()
    return model, metrics


def _starting_point(model, opt, sched, args, task, ckpt: dict, out: Path, world: int):
    """(step, epoch, best, batches of the epoch drawn, recorded args or None) where the run
    starts: 0 with --init's weights loaded (or the model's own start), or where a resumed
    run's last.pt left off, with its model, optimiser, schedule and RNG restored."""
    if getattr(args, "init", None) and not args.resume:
        # Start from trained weights: a training checkpoint, a shipped weight file or the
        # authors' released checkpoint, converted and loaded strictly (weights_only=True
        # unless --trust_checkpoint; models/reference_checkpoints.py).
        from models.reference_checkpoints import load_init_weights
        load_init_weights(model, args.init, task.model_name, args)
    if not args.resume:
        return 0, 0, -math.inf, 0, None
    recorded = ckpt.get("args")
    check_resume_flags(args, recorded)
    model.load_state_dict(checkpoint.model_state(ckpt, out / "last.pt"))
    opt.load_state_dict(ckpt["optimizer"])
    sched.load_state_dict(ckpt["scheduler"])
    step, epoch, best = ckpt["step"], ckpt["epoch"], ckpt["best"]
    # Checkpoints from before the position was stored: infer it from the step count
    # (exact unless the cache grew since the epoch began).
    drawn = ckpt.get("batch_in_epoch", step - sum_steps_before(epoch, task, world))
    # The position counts each process's batches: on another number of processes the
    # same share of the epoch is drawn (1 -> 2 skipped half of it, 2 -> 1 trained half
    # of it again).
    drawn = drawn * recorded_world(recorded or {}) // world
    checkpoint.set_rng_state(ckpt["rng"])
    return step, epoch, best, drawn, recorded


def _epoch_too_short(args, task, k: int, world: int) -> ValueError:
    per_batch = (f" of --pairs_per_batch {args.pairs_per_batch} images"
                 if task.model_name == "carhynet" else "")
    return ValueError(f"an epoch holds fewer than --accumulate {k} batches{per_batch} per "
                      f"process ({world} processes): use more training images, fewer "
                      f"processes, a smaller {'--pairs_per_batch or ' if per_batch else ''}"
                      f"--accumulate")


MAX_NONFINITE_STEPS = 10


class NonFiniteError(RuntimeError):
    """Too many steps in a row had a non-finite loss or gradient."""


def _check_nonfinite(count: int, step: int, main: bool) -> None:
    """Report a step skipped for a non-finite loss or gradient; stop the run after
    MAX_NONFINITE_STEPS in a row, which no single bad pair explains (the model or the rate is
    broken), with last.pt left at the last good save."""
    if main:
        tqdm.write(f"warning: step {step} skipped: non-finite loss or gradient "
                   f"({count} in a row)")
    if count >= MAX_NONFINITE_STEPS:
        raise NonFiniteError(f"{count} steps in a row had a non-finite loss or gradient (up to "
                           f"step {step}); the weights were not updated by them. Lower --lr "
                           "or look at the data, then --resume")


def _note_growth(task, world: int, k: int, total: int, epoch: int) -> None:
    """One line when an epoch of a growing cache no longer fits the steps --epochs gave."""
    per_epoch = steps_per_epoch(task, world, k)
    if epoch > 0 and per_epoch * (epoch + 1) > total:
        tqdm.write(f"note: epoch {epoch + 1} holds {per_epoch} steps (the pair cache grew); "
                   f"the run stops at step {total}, fixed when it began "
                   "(--max_steps sets another length)")


def _groups(batches, k: int):
    """Consecutive groups of ``k`` batches; a last, shorter group is dropped."""
    group = []
    for batch in batches:
        group.append(batch)
        if len(group) == k:
            yield group
            group = []


def _accumulated_step(ddp, model, opt, task, group, device, args, world):
    """One optimiser step on the mean loss of ``group``'s batches.

    Returns (mean loss over the processes, the batches' mean logged scalars). Each batch is
    backpropagated on its own (memory of one batch); DDP all-reduces only on the last one.
    """
    opt.zero_grad(set_to_none=True)
    if getattr(args, "bn_frozen", False):
        freeze_batchnorm(model)       # again each step: validation put the model in train mode
    losses, sums = [], {}
    for i, batch in enumerate(group):
        sync = i == len(group) - 1 or world == 1
        with (nullcontext() if sync else ddp.no_sync()):
            with torch.autocast(device.split(":")[0], dtype=torch.bfloat16, enabled=args.bf16):
                loss, scalars = task.loss(ddp, batch, device)
            (loss / len(group)).backward()
        losses.append(float(loss.detach()))
        for name, value in scalars.items():
            sums[name] = sums.get(name, 0.0) + float(value)
    # (an infinite bound only measures the norm, which the finite check below reads)
    norm = torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip_grad or math.inf)
    # A non-finite loss or gradient (a degenerate pair, an overflow) would write NaN into every
    # weight it reaches: skip the update instead, on every process alike (glue-factory's users
    # report what training on after a NaN does to a run).
    finite = math.isfinite(float(norm)) and all(math.isfinite(v) for v in losses)
    if all_reduce_mean(float(finite), world, device) == 1.0:
        opt.step()
        skipped = 0.0
    else:
        opt.zero_grad(set_to_none=True)
        skipped = 1.0
    mean = all_reduce_mean(sum(losses) / len(losses), world, device)
    scalars = {name: value / len(group) for name, value in sums.items()}
    if skipped:
        scalars["skipped_nonfinite"] = skipped
    return mean, scalars


def sum_steps_before(epoch: int, task, world: int) -> int:
    return epoch * task.steps_per_epoch(world)


def recorded_world(recorded: dict) -> int:
    """The number of processes a run's recorded args trained on (--gpus, else --procs)."""
    gpus = recorded.get("gpus")
    if gpus and str(gpus) != "None":
        return len([g for g in str(gpus).split(",") if g.strip()])
    return int(recorded.get("procs") or 1)


def check_resume_flags(args, recorded: dict | None) -> None:
    """Refuse, in one line, a resume whose flags would build other parameters, validate on
    other pairs, count other steps or optimise something else than the run recorded."""
    recorded = checkpoint.with_flag_history(recorded)
    check_same_architecture(args, recorded)
    check_same_validation(args, recorded)
    check_same_accumulation(args, recorded)
    check_same_objective(args, recorded)


VALIDATION_ARGS = ("val_pairs", "val_seeds", "val_keypoints", "max_keypoints", "graph", "val",
                   "heldout", "split_seed", "val_refine", "val_ransac_seeds")


def check_same_validation(args, recorded: dict | None) -> None:
    """Refuse to resume under another validation: the run's best score (which decides best.pt)
    would then compare figures measured on different pairs."""
    # Runs from before --val_seeds validated seed 0, those from before --val_refine unrefined,
    # those from before --val_ransac_seeds under RANSAC seed 0.
    defaults = {"val_seeds": ["0"], "val_refine": False, "val_ransac_seeds": ["0"]}
    recorded = {**defaults, **(recorded or {})}
    now = checkpoint.plain_args({k: getattr(args, k, defaults.get(k)) for k in VALIDATION_ARGS})
    changed = [k for k in VALIDATION_ARGS if k in recorded and recorded[k] != now[k]]
    if changed:
        raise ValueError("--resume with other validation settings than the run's ("
                         + ", ".join(f"--{k} {recorded[k]} -> {now[k]}" for k in changed)
                         + "): start a new --output, e.g. with --init <run>/best.pt")


# Flags that change the matcher's parameter shapes (with their defaults, which a run recorded
# before the flag existed used): a resumed run must keep them.
ARCHITECTURE_FLAGS = {"keypoint_inputs": "xy", "aggregator": "mean"}


def check_same_architecture(args, recorded: dict | None) -> None:
    """Refuse to resume with a flag that builds other parameters than the checkpoint holds."""
    if getattr(args, "model", "gims") != "gims":
        return
    for key, default in ARCHITECTURE_FLAGS.items():
        if not hasattr(args, key):
            continue
        before = (recorded or {}).get(key, default)
        if before != getattr(args, key):
            raise ValueError(f"--resume with --{key} {getattr(args, key)}, the run used "
                             f"{before}: start a new --output, e.g. with --init <run>/last.pt")


# Flags that define what the steps optimise: the optimiser and its schedule (whose state a
# resume restores, so a new --lr would be silently ignored), the loss and the training pairs
# (their images, their seed, online or cached, and the CAR-HyNet that describes them).
# --bf16, --threads, --max_steps and the logging flags may change under --resume.
OBJECTIVE_ARGS = ("lr", "weight_decay", "optimizer", "group_lr", "schedule", "warmup",
                  "clip_grad", "batch_size", "pairs_per_batch", "margin", "hynet_form",
                  "positive_px",
                  "pos_weight", "neg_weight", "near_miss_weight", "near_miss_px",
                  "near_miss_target", "shift_negatives", "shift_margin", "shift_weight",
                  "match_weight",
                  "bn_frozen", "beta", "alpha", "theta", "size", "no_photometric", "perspective",
                  "ema", "ema_tau", "data", "seed", "pairs", "carhynet_weights",
                  "keypoint_normalization")


def check_same_objective(args, recorded: dict | None) -> None:
    """Refuse to resume with another optimiser, schedule, loss or training-pair setting: the
    run's steps would then optimise two things under one recorded command. A flag the run did
    not record (it predates the flag) is not checked."""
    recorded = recorded or {}
    now = checkpoint.plain_args({k: getattr(args, k, None) for k in OBJECTIVE_ARGS})
    # --keypoint_normalization left unset takes the run's own (apply_keypoint_normalization);
    # a run that recorded none used the model's default, which an explicit value may name
    inherited = ({"keypoint_normalization"} if None in (now.get("keypoint_normalization"),
                                                         recorded.get("keypoint_normalization"))
                 else set())
    changed = [k for k in OBJECTIVE_ARGS
               if k in recorded and recorded[k] != now[k] and k not in inherited]
    if changed:
        raise ValueError("--resume with other training settings than the run's ("
                         + ", ".join(f"--{k} {recorded[k]} -> {now[k]}" for k in changed)
                         + "): start a new --output, e.g. with --init <run>/last.pt")


def check_same_accumulation(args, recorded: dict | None) -> None:
    """Refuse to resume with another --accumulate: the stored position in the epoch counts
    batches, the step count optimiser steps, and the two would no longer agree."""
    before = int((recorded or {}).get("accumulate") or 1)
    if before != accumulation(args):
        raise ValueError(f"--resume with --accumulate {accumulation(args)}, the run used "
                         f"{before}: start a new --output, e.g. with --init <run>/last.pt")


def _validate(model, task, device, main, step, best, log, out, extra, world):
    opt, sched, total, epoch, args, drawn, average = extra
    metrics = {}
    if main:
        # With --ema the average is the candidate: it is what best.pt ships.
        metrics = task.validate(model if average is None else average.model, device)
        log.write(step=step, validation=metrics)
        tqdm.write(f"step {step}: validation " +
                   ", ".join(f"{k} {v:.4g}" for k, v in metrics.items()
                             if isinstance(v, (int, float))))
        _draw_curves(out)
        if metrics["score"] > best:
            best = metrics["score"]
            state = _state(model, opt, sched, step, total, epoch, best, args, task, drawn,
                           average)
            state["validation"] = metrics
            atomic_torch_save(state, out / "best.pt")
    if world > 1:
        dist.barrier()
    return metrics, best


def _draw_curves(out: Path) -> None:
    """Redraw out/curves.png (training.curves). A picture that cannot be drawn is reported and
    the run goes on: the log it is drawn from is complete either way."""
    from training.curves import plot_curves
    try:
        plot_curves(out / "log.jsonl", out / "curves.png")
    except (OSError, ValueError, RuntimeError) as exc:
        tqdm.write(f"warning: curves.png not drawn: {exc}")

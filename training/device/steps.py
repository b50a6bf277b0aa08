"""`device_run train` (on the device): matcher steps on the GPU, on the pool's freshest pair,
until --minutes; log.jsonl, summary.json and the weights in parts into --out."""
from __future__ import annotations

import argparse
import collections
import json
import math
import os
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch

from training.device.pack import check_output_dir
from training.device.pairs import PairPipeline, init_worker
from training.device.parts import save_parts


def build_matcher(init: str | None, device: str, trust_checkpoint: bool = False):
    """The matcher with the pure-torch SAGE, from ``init`` (a weight file or run checkpoint)
    or, without one, in the descriptor-preserving initialisation."""
    from models.gnn_matcher import GNNMatcher
    from models.matcher_init import DEFAULT_SCALE, descriptor_preserving_init_
    from models.reference_checkpoints import load_init_weights, read_init_file
    model = GNNMatcher({"sage_backend": "torch"})
    if init:
        ckpt = read_init_file(init, trust_checkpoint)      # read once, for both uses
        print(load_init_weights(model, init, "gims", argparse.Namespace(
            keypoint_normalization=None, trust_checkpoint=trust_checkpoint), ckpt), flush=True)
        threshold = init_match_threshold(ckpt)
        if threshold is not None:
            # The start's own threshold (the shipped file's was picked on validation) travels
            # with the returned weights, as it would through train.py's export.
            model.config.match_threshold = threshold
    else:
        descriptor_preserving_init_(model, DEFAULT_SCALE)
    return model.to(device)


def init_match_threshold(ckpt) -> float | None:
    """The match threshold an --init file's object holds: a weight file's config, or the
    threshold a run checkpoint's validation picked; None when it holds neither."""
    if not isinstance(ckpt, dict):
        return None
    for source in (ckpt.get("config"), ckpt.get("validation")):
        if isinstance(source, dict) and isinstance(source.get("match_threshold"), (int, float)):
            return float(source["match_threshold"])
    return None


def loss_weights(args) -> dict:
    """matcher_pair_loss' term weights, --pos_weight / --neg_weight (defaults filled in)."""
    return {"pos_weight": args.pos_weight, "neg_weight": args.neg_weight}


def probe_loss(model, pairs: list[dict], device: str, weights: dict) -> float:
    """Mean training loss (train mode, 100 Sinkhorn iterations, no update) over ``pairs``,
    its terms weighted as in training (``weights``, ``loss_weights``). BatchNorm's running
    statistics are put back afterwards: probing must not change the model."""
    from training.tasks import matcher_pair_loss
    saved = {name: b.clone() for name, b in model.named_buffers()}
    with torch.no_grad():
        loss = float(np.mean([float(matcher_pair_loss(model, p, device, **weights)[0])
                              for p in pairs]))
        for name, b in model.named_buffers():
            b.copy_(saved[name])
    return loss


class RunLog:
    """log.jsonl of the run (and the same lines on stdout), each with its time since start."""

    def __init__(self, path: Path, start: float | None = None):
        self.start = time.perf_counter() if start is None else start
        self.file = open(path, "w")

    def write(self, **record) -> None:
        record["t"] = round(time.perf_counter() - self.start, 1)
        line = json.dumps(record)
        self.file.write(line + "\n")
        self.file.flush()
        print(line, flush=True)


def next_pair(pipe: PairPipeline, fresh: collections.deque, buffer: collections.deque,
              workers: int, deadline: float | None = None) -> tuple[dict, bool]:
    """The oldest fresh pair if one is ready, else one of the recent pairs again; bool: fresh.
    Fresh pairs are only collected while fewer than ``workers`` wait, so memory stays bounded
    when the GPU is slower than the pool (the pool then idles on its finished jobs). With no
    pair at all it waits for one until ``deadline`` (``PairPipeline.ready``)."""
    if len(fresh) < workers:
        fresh.extend(pipe.ready(block=not buffer and not fresh, deadline=deadline))
    if fresh:
        buffer.append(fresh.popleft())
        return buffer[-1], True
    return buffer[random.randrange(len(buffer))], False


def train_steps(model, opt, sched, pipe, probe, args, log: RunLog, save_mid,
                counts: dict, until: float, workers: int, weights: dict) -> None:
    """Optimiser steps until --max_steps or ``until`` (perf_counter), the loss' terms weighted
    by ``weights`` (``loss_weights``), counted in ``counts`` (steps, fresh_pairs,
    skipped_pairs: kept if a step raises). A pair whose loss is not finite is left out of
    its step (counted), so one bad pair cannot end the run."""
    from training.tasks import matcher_pair_loss
    device = args.device
    fresh, buffer = collections.deque(), collections.deque(maxlen=args.buffer)
    losses, mid_at = [], log.start + (until - log.start) / 2
    end = log.start + 60 * args.minutes               # no wait for a pair outlives --minutes
    while counts["steps"] < args.max_steps and time.perf_counter() < until:
        opt.zero_grad(set_to_none=True)
        for _ in range(args.pairs_per_step):          # the mean gradient of several pairs
            pair, is_fresh = next_pair(pipe, fresh, buffer, workers, end)
            counts["fresh_pairs"] += is_fresh
            with torch.autocast(device.split(":")[0], dtype=torch.bfloat16, enabled=args.bf16):
                loss, _ = matcher_pair_loss(model, pair, device, **weights)
            if not torch.isfinite(loss):
                counts["skipped_pairs"] += 1
                continue
            (loss / args.pairs_per_step).backward()
            losses.append(float(loss.detach()))
        torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip_grad or math.inf)
        opt.step()
        sched.step()
        counts["steps"] += 1
        step = counts["steps"]
        if step % args.log_every == 0:
            log.write(step=step, loss=float(np.mean(losses)) if losses else None,
                      pairs_made=pipe.made, pairs_failed=pipe.failed,
                      bin_score=float(model.bin_score), **counts)
            losses = []
        if step % args.probe_every == 0:
            log.write(event="probe", step=step,
                      probe_loss=probe_loss(model, probe, device, weights))
        if save_mid is not None and time.perf_counter() > mid_at:
            save_mid(step)
            save_mid = None


def prepare_run(args) -> tuple[list[str], torch.nn.Module, torch.optim.Optimizer]:
    """(image paths, matcher, optimiser) of the run, from inputs the user may have got wrong,
    all checked before --out is touched (a refused run must not truncate an earlier run's
    log.jsonl) and before the pool starts (a worker that cannot start costs a device start).
    --device / --pair_device were checked by parse_args."""
    from datasets.errors import DatasetError
    from datasets.images import list_images
    from models.weights import load_carhynet
    from training.optim import make_optimizer, parse_group_lrs
    paths = [str(p) for p in list_images(args.data).paths]
    if not (Path(args.data) / "manifest.json").is_file():   # a plain folder: its held-out too
        raise DatasetError(f"--data {args.data} is not a pack (no manifest.json): make one with "
                           f"`python -m training.device_run pack --data FOLDER --out PACK`, "
                           f"which leaves out the held-out and validation images")
    check_output_dir(Path(args.out), "--out")
    group_lrs = parse_group_lrs(args.group_lr)
    try:                                           # what every worker loads: there, readable
        load_carhynet(args.carhynet_weights, "cpu")
    except (FileNotFoundError, ValueError) as exc:  # its text names train.py's --weights
        raise type(exc)(f"--carhynet_weights: {exc}") from None
    torch.manual_seed(args.seed)                   # after CAR-HyNet's own random init
    random.seed(args.seed)
    model = build_matcher(args.init, args.device, args.trust_checkpoint)
    model.train()
    opt = make_optimizer(model, args.lr, args.weight_decay, args.optimizer, group_lrs)
    return paths, model, opt


def train(args) -> dict:
    """The device run: pairs from a process pool, matcher steps on the GPU, until --minutes.
    Whatever happens after the first pairs, the weights trained so far are saved: a device
    call cannot be repeated at will."""
    import multiprocessing as mp
    from models.weights import carhynet_sha1
    from training.optim import make_scheduler
    start = time.perf_counter()                    # --minutes counts the checks too
    paths, model, opt = prepare_run(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = RunLog(out / "log.jsonl", start)
    until = log.start + 60 * args.minutes - args.reserve_s    # then the final probe and save
    end = log.start + 60 * args.minutes          # no wait for a pair outlives --minutes
    workers = args.workers or max(1, (os.cpu_count() or 2) - 1)
    weights = loss_weights(args)
    sched = make_scheduler(opt, args.warmup, args.max_steps, "constant")
    graph_params = dict(beta=args.beta, alpha=args.alpha, theta=args.theta) \
        if args.graph == "agc" else {}
    meta = {"command": " ".join(sys.argv), "args": dict(vars(args)),
            "images": len(paths), "carhynet_sha1": carhynet_sha1(args.carhynet_weights)}
    log.write(event="start", images=len(paths), workers=workers, device=args.device,
              gpu=torch.cuda.get_device_name(0) if torch.cuda.is_available() else None)

    def save(tag: str, step: int) -> None:
        save_parts(model, out, tag, dict(meta, step=step))
        log.write(event="saved", tag=tag, step=step)

    from common.interrupt import signals_ignored
    ctx = mp.get_context("spawn")          # CUDA in the workers needs spawned processes
    with signals_ignored():                # a Ctrl-C is this process's to act on, not theirs
        pool = ctx.Pool(workers, init_worker,
                        (paths, tuple(args.size), args.max_keypoints, args.carhynet_weights,
                         args.pair_device, args.graph, graph_params, args.seed))
    interrupted = False
    with pool:
        pipe = PairPipeline(pool, len(paths), depth=2 * workers, seed=args.seed)
        probe = []
        while len(probe) < args.probe_pairs:   # PairError if the pool makes none in time
            probe += pipe.ready(block=True, deadline=end)
        probe = probe[:args.probe_pairs]      # never trained on
        log.write(event="probe", step=0,
                  probe_loss=probe_loss(model, probe, args.device, weights))
        counts, error = {"steps": 0, "fresh_pairs": 0, "skipped_pairs": 0}, None
        try:
            train_steps(model, opt, sched, pipe, probe, args, log,
                        lambda step: save("mid", step), counts, until, workers, weights)
        except Exception as exc:          # keep what was trained: see the docstring
            error = repr(exc)
            log.write(event="error", error=error)
        except KeyboardInterrupt:         # Ctrl-C or SIGTERM: the same, then say so
            interrupted, error = True, "interrupted"
            log.write(event="error", error=error)
        pool.terminate()
    summary = {**counts, "pairs_made": pipe.made, "pairs_failed": pipe.failed,
               "error": error, "probe_loss_final": probe_loss(model, probe, args.device, weights)}
    save("final", counts["steps"])
    summary["seconds"] = round(time.perf_counter() - log.start, 1)
    log.write(event="end", **summary)
    log.file.close()
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    if interrupted:
        raise KeyboardInterrupt
    return summary

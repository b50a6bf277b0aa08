"""Does a training step from the descriptor-preserving start lower the loss? A learning-rate probe.

    python benchmarks/matcher_lr_probe.py --lrs 1e-4 1e-5 --steps 12
    python benchmarks/matcher_lr_probe.py --checkpoints runs/X/last.pt    # loss of checkpoints
    python benchmarks/matcher_lr_probe.py --optimizers adam:1e-5 sgd:1e-2 --steps 60 \
        --train_pairs 30 --pairs 6 --pair_cache /tmp/probe_pairs.pt       # loss on unseen pairs
    python benchmarks/matcher_lr_probe.py --line_search all sage gnn --train_pairs 24 --pairs 6 \
        --pair_cache /tmp/probe_pairs.pt        # step along the mean gradient of 24 pairs
    python benchmarks/matcher_lr_probe.py --line_search all --start runs/X/best.pt ...  # from X

Fresh training-distribution pairs (TRAIN preset, 640x480, 1,024 keypoints, AGC 25/7/8, the
shipped CAR-HyNet) from training images, drawn with a seed no training run uses. For each
learning rate: Adam (the training optimiser, no weight decay) from the init, cycling over the
pairs; it prints each step's loss, so a rate that wrecks the start shows at once (at 1e-4 the
second step's loss is ~20x the first's). With --checkpoints: the mean loss of each checkpoint
and of the init on the same pairs, train mode and eval mode (is training lowering the loss on
pairs it has not seen?). With --line_search: the mean gradient over the training pairs (full
batch, no optimiser noise), then the loss on 6 of those pairs and on the unseen pairs after
one step of length eta (the L2 norm of the whole parameter change) along it, restricted to
each named parameter group (all, sage, gnn, kenc, final_proj, bin_score): does any descent
direction the training pairs agree on carry over to other pairs?
"""
from __future__ import annotations

import argparse
import math
import os
import pickle
import sys
from pathlib import Path

os.environ.setdefault("DGLBACKEND", "pytorch")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from matching.cli import (OneLineErrorParser, at_least, check_ranges, output_file_error,  # noqa: E402
                          report_errors)

GRAPH = dict(beta=25.0, alpha=7.0, theta=8)
GROUPS = ("all", "sage", "gnn", "kenc", "final_proj", "bin_score")   # --line_search
PAIR_KEYS = {"kpts0", "kpts1", "desc0", "desc1", "graph0", "graph1", "gt0", "gt1", "size"}
# A step size or learning rate of NaN, inf, 0 or below probes nothing (NaN fails the test).
POSITIVE = (lambda v: 0 < v < math.inf, "> 0 and finite")
RANGES = {"pairs": at_least(1), "keypoints": at_least(2), "steps": at_least(1),
          "train_pairs": at_least(1), "eval_every": at_least(1)}
LIST_RANGES = {"lrs": POSITIVE, "etas": POSITIVE}


def probe_pairs(data: str, count: int, keypoints: int) -> list[dict]:
    from datasets.split import split_images
    from datasets.images import list_images
    from datasets.online_pairs import OnlineMatcherPairs, build_training_pair
    train = split_images(list_images(data).paths, 200, 50, 0)["train"]
    source = OnlineMatcherPairs(train, "weights", max_keypoints=keypoints, seed=999, epoch=5)
    step = max(1, len(train) // count)
    return [build_training_pair(source.describe(i * step), keypoints, "agc", GRAPH)
            for i in range(count)]


def cached_pairs(path: str | None, make, needed: int, keypoints: int) -> list[dict]:
    """make() once; with a path, keep the pairs there for the next probe (they take minutes).
    A kept file must hold ``needed`` pairs drawn with ``keypoints`` (ValueError if not)."""
    from common.atomic_files import atomic_write
    if path and Path(path).is_file():
        return load_pair_cache(path, needed, keypoints)
    pairs = make()
    if path:
        atomic_write(path, lambda tmp: torch.save(pairs, tmp))    # never a cut-off cache
    return pairs


def load_pair_cache(path: str, needed: int, keypoints: int) -> list[dict]:
    """The first ``needed`` pairs of a --pair_cache file; ValueError naming it when it is not
    one, holds fewer, or was drawn with another --keypoints (its pairs would be used silently)."""
    try:
        pairs = torch.load(path, weights_only=False)
    except (EOFError, RuntimeError, pickle.UnpicklingError) as exc:
        raise ValueError(f"--pair_cache {path}: not a pair cache (truncated or not a torch "
                         f"file: {type(exc).__name__})") from None
    if not (isinstance(pairs, list) and pairs
            and all(isinstance(q, dict) and PAIR_KEYS <= q.keys() for q in pairs)):
        raise ValueError(f"--pair_cache {path}: not a pair cache of this script "
                         "(a list of training pairs)")
    if len(pairs) < needed:
        raise ValueError(f"--pair_cache {path} holds {len(pairs)} pairs, fewer than --pairs + "
                         f"--train_pairs = {needed}; give another path to draw them")
    most = max(max(len(q["kpts0"]), len(q["kpts1"])) for q in pairs)
    if most != keypoints:
        raise ValueError(f"--pair_cache {path} holds pairs of up to {most} keypoints, not "
                         f"--keypoints {keypoints}; pass --keypoints {most} to use it")
    return pairs[:needed]


def checkpoint_matcher(path: str):
    """A GNNMatcher holding the 'model' state of a run's checkpoint; ValueError naming the
    file when it is unreadable, holds no 'model' state or one of another architecture."""
    from models.gnn_matcher import GNNMatcher, load_matcher_state
    from models.weights import load_checkpoint
    if not Path(path).is_file():
        raise ValueError(f"--checkpoints {path}: no checkpoint file there")
    ckpt = load_checkpoint(path, "cpu", trust_checkpoint=True)   # as torch.load(weights_only=False)
    state = ckpt.get("model") if isinstance(ckpt, dict) else None
    if not isinstance(state, dict):
        raise ValueError(f"--checkpoints {path}: not a training checkpoint (no 'model' state)")
    model = GNNMatcher()
    load_matcher_state(model, state, f"--checkpoints {path}")
    return model


def optimizer_spec(text: str) -> str:
    """argparse type of --optimizers: ``kind:lr`` with a known kind and a positive lr."""
    from training.optim import OPTIMIZERS
    kind, _, lr = text.partition(":")
    if kind not in OPTIMIZERS:
        raise argparse.ArgumentTypeError(f"{text!r}: the optimiser is one of "
                                         f"{', '.join(OPTIMIZERS)} (KIND:LR, e.g. adam:1e-5)")
    try:
        ok = POSITIVE[0](float(lr))
    except ValueError:
        ok = False
    if not ok:
        raise argparse.ArgumentTypeError(f"{text!r}: the learning rate after ':' must be "
                                         f"{POSITIVE[1]} (KIND:LR, e.g. adam:1e-5)")
    return text


def pair_loss(model, pair) -> torch.Tensor:
    from models.losses import assignment_nll
    from training.tasks import matcher_inputs
    out = model(matcher_inputs(pair, "cpu"))
    gt0, gt1 = (torch.from_numpy(pair[k]) for k in ("gt0", "gt1"))
    return assignment_nll(out["log_assignment"], gt0, gt1)["total"]


START: str | None = None   # --start: probe from this matcher instead of the init


def init_model():
    """The descriptor-preserving init, or the matcher of --start loaded as ``train.py --init``
    loads it (a weights/ file or a run's best.pt / last.pt)."""
    from argparse import Namespace
    from models.gnn_matcher import GNNMatcher
    from models.matcher_init import descriptor_preserving_init_
    from models.reference_checkpoints import load_init_weights
    torch.manual_seed(0)
    model = descriptor_preserving_init_(GNNMatcher())
    if START is not None:
        load_init_weights(model, START, "gims", Namespace(trust_checkpoint=True))
    return model


def run_lr(lr: float, pairs: list[dict], steps: int) -> None:
    from training.optim import make_optimizer
    model = init_model().train()
    opt = make_optimizer(model, lr, 0.0)
    losses = []
    for step in range(steps):
        loss = pair_loss(model, pairs[step % len(pairs)])
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        losses.append(float(loss))
    print(f"lr {lr:g}: " + " ".join(f"{v:.3f}" for v in losses))


def run_optimizer(spec: str, train_pairs: list[dict], test_pairs: list[dict], steps: int,
                  eval_every: int) -> None:
    """Train the init with optimiser ``kind:lr``; print the mean loss on unseen pairs."""
    from training.optim import make_optimizer, make_scheduler
    kind, lr = spec.split(":")
    model = init_model().train()
    opt = make_optimizer(model, float(lr), 0.0, kind)
    sched = make_scheduler(opt, 10, steps, "constant")
    curve = [f"0: {train_mode_loss(model, test_pairs):.3f}"]
    for step in range(1, steps + 1):
        model.train()
        loss = pair_loss(model, train_pairs[(step - 1) % len(train_pairs)])
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        sched.step()
        if step % eval_every == 0 or step == steps:
            curve.append(f"{step}: {train_mode_loss(model, test_pairs):.3f}")
    print(f"{spec}: unseen-pair loss by step  " + "  ".join(curve), flush=True)


def parameter_group(name: str) -> str:
    """'sage', 'gnn' (attention), 'kenc' (position encoder), 'final_proj' or 'bin_score'."""
    from training.optim import top_level_name
    return top_level_name(name)


def mean_gradient(model, pairs: list[dict]) -> dict[str, torch.Tensor]:
    """The full-batch gradient of the mean pair loss over ``pairs``, by parameter name."""
    grads = {n: torch.zeros_like(p) for n, p in model.named_parameters()}
    for pair in pairs:
        model.zero_grad()
        pair_loss(model, pair).backward()
        for n, p in model.named_parameters():
            if p.grad is not None:
                grads[n] += p.grad / len(pairs)
    return grads


def run_line_search(groups: list[str], etas: list[float], train_pairs: list[dict],
                    test_pairs: list[dict]) -> None:
    """Print the loss on 6 training pairs and on the unseen pairs after a step of length eta
    along the (normalised) mean training gradient of each parameter group."""
    model = init_model().train()
    grads = mean_gradient(model, train_pairs)
    start = {n: p.detach().clone() for n, p in model.named_parameters()}
    seen = train_pairs[:6]
    print(f"init: trained-on {train_mode_loss(model, seen):.4f}  "
          f"unseen {train_mode_loss(model, test_pairs):.4f}")
    for group in groups:
        chosen = {n for n in grads if group == "all" or parameter_group(n) == group}
        norm = torch.sqrt(sum((grads[n] ** 2).sum() for n in chosen))
        for eta in etas:
            with torch.no_grad():
                for n, p in model.named_parameters():
                    p.copy_(start[n])
                    if n in chosen:
                        p -= eta * grads[n] / norm
            print(f"{group} (gradient norm {float(norm):.3g}) eta {eta:g}: trained-on "
                  f"{train_mode_loss(model, seen):.4f}  unseen "
                  f"{train_mode_loss(model, test_pairs):.4f}", flush=True)


def train_mode_loss(model, pairs) -> float:
    """Mean loss over ``pairs`` in train mode (as training sees it)."""
    return mean_losses(model, pairs, ("train",))["train"]


@torch.no_grad()
def mean_losses(model, pairs, modes=("train", "eval")) -> dict:
    out = {}
    for mode in modes:
        model.train(mode == "train")
        out[mode] = float(np.mean([float(pair_loss(model, p)) for p in pairs]))
    return out


def parse_args(argv=None) -> argparse.Namespace:
    p = OneLineErrorParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default="../shared/data/train-photos")
    p.add_argument("--pairs", type=int, default=3)
    p.add_argument("--keypoints", type=int, default=1024)
    p.add_argument("--lrs", type=float, nargs="*", default=[1e-4, 1e-5])
    p.add_argument("--steps", type=int, default=12)
    p.add_argument("--checkpoints", nargs="*", default=[])
    p.add_argument("--optimizers", nargs="*", default=[], metavar="KIND:LR", type=optimizer_spec)
    p.add_argument("--train_pairs", type=int, default=24, help="--optimizers: pairs trained on")
    p.add_argument("--eval_every", type=int, default=20)
    p.add_argument("--pair_cache", help="keep the drawn pairs in this file for later probes")
    p.add_argument("--line_search", nargs="*", default=[], metavar="GROUP", choices=GROUPS,
                   help=", ".join(GROUPS))
    p.add_argument("--etas", type=float, nargs="*", default=[1e-3, 1e-2, 1e-1])
    p.add_argument("--start", help="probe from this matcher (weights/ file or a run's "
                                   "checkpoint) instead of the descriptor-preserving init")
    args = p.parse_args(argv)
    check_ranges(p, args, RANGES, LIST_RANGES)
    unseen = args.line_search or args.optimizers
    if unseen and args.checkpoints:
        p.error("--checkpoints cannot be combined with --line_search or --optimizers")
    if args.pair_cache and not unseen:
        p.error("--pair_cache is used by --line_search and --optimizers only")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    return report_errors(lambda: _run(args))


def _run(args) -> int:
    global START
    START = args.start
    if START is not None:
        init_model()                    # a bad --start stops here, before the pairs are drawn
    if args.line_search or args.optimizers:
        if args.pair_cache:
            problem = output_file_error("pair_cache", args.pair_cache)   # before the drawing
            if problem:
                raise ValueError(problem)
        needed = args.pairs + args.train_pairs
        drawn = cached_pairs(args.pair_cache, lambda: probe_pairs(
            args.data, needed, args.keypoints), needed, args.keypoints)
        test, train = drawn[:args.pairs], drawn[args.pairs:]
        if args.line_search:
            run_line_search(args.line_search, args.etas, train, test)
        for spec in args.optimizers:
            run_optimizer(spec, train, test, args.steps, args.eval_every)
        return 0
    checkpoints = [(path, checkpoint_matcher(path)) for path in args.checkpoints]
    pairs = probe_pairs(args.data, args.pairs, args.keypoints)
    if checkpoints:
        print(f"init: {mean_losses(init_model(), pairs)}")
        for path, model in checkpoints:
            print(f"{path}: {mean_losses(model, pairs)}")
        return 0
    for lr in args.lrs:
        run_lr(lr, pairs, args.steps)
    return 0


if __name__ == "__main__":
    sys.exit(main())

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
import os
import sys
from pathlib import Path

os.environ.setdefault("DGLBACKEND", "pytorch")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

GRAPH = dict(beta=25.0, alpha=7.0, theta=8)


def probe_pairs(data: str, count: int, keypoints: int) -> list[dict]:
    from datasets.feature_cache import split_images
    from datasets.images import list_images
    from datasets.online_pairs import OnlineMatcherPairs, build_training_pair
    train = split_images(list_images(data).paths, 200, 50, 0)["train"]
    source = OnlineMatcherPairs(train, "weights", max_keypoints=keypoints, seed=999, epoch=5)
    step = max(1, len(train) // count)
    return [build_training_pair(source.describe(i * step), keypoints, "agc", GRAPH)
            for i in range(count)]


def cached_pairs(path: str | None, make) -> list[dict]:
    """make() once; with a path, keep the pairs there for the next probe (they take minutes)."""
    if path and Path(path).is_file():
        return torch.load(path, weights_only=False)
    pairs = make()
    if path:
        torch.save(pairs, path)
    return pairs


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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default="../shared/data/train-photos")
    p.add_argument("--pairs", type=int, default=3)
    p.add_argument("--keypoints", type=int, default=1024)
    p.add_argument("--lrs", type=float, nargs="*", default=[1e-4, 1e-5])
    p.add_argument("--steps", type=int, default=12)
    p.add_argument("--checkpoints", nargs="*", default=[])
    p.add_argument("--optimizers", nargs="*", default=[], metavar="KIND:LR")
    p.add_argument("--train_pairs", type=int, default=24, help="--optimizers: pairs trained on")
    p.add_argument("--eval_every", type=int, default=20)
    p.add_argument("--pair_cache", help="keep the drawn pairs in this file for later probes")
    p.add_argument("--line_search", nargs="*", default=[], metavar="GROUP",
                   help="all, sage, gnn, kenc, final_proj, bin_score")
    p.add_argument("--etas", type=float, nargs="*", default=[1e-3, 1e-2, 1e-1])
    p.add_argument("--start", help="probe from this matcher (weights/ file or a run's "
                                   "checkpoint) instead of the descriptor-preserving init")
    args = p.parse_args(argv)
    global START
    START = args.start
    if args.line_search or args.optimizers:
        drawn = cached_pairs(args.pair_cache, lambda: probe_pairs(
            args.data, args.pairs + args.train_pairs, args.keypoints))
        test, train = drawn[:args.pairs], drawn[args.pairs:]
        if args.line_search:
            run_line_search(args.line_search, args.etas, train, test)
        for spec in args.optimizers:
            run_optimizer(spec, train, test, args.steps, args.eval_every)
        return 0
    pairs = probe_pairs(args.data, args.pairs, args.keypoints)
    if args.checkpoints:
        from models.gnn_matcher import GNNMatcher
        print(f"init: {mean_losses(init_model(), pairs)}")
        for path in args.checkpoints:
            model = GNNMatcher()
            model.load_state_dict(torch.load(path, map_location="cpu", weights_only=False)["model"])
            print(f"{path}: {mean_losses(model, pairs)}")
        return 0
    for lr in args.lrs:
        run_lr(lr, pairs, args.steps)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark the GNN matcher forward pass on CPU (eval, no_grad, 20 Sinkhorn iterations).

Each size runs in a fresh subprocess, so peak memory is not polluted by earlier sizes:
    peak RSS   = resource.getrusage(RUSAGE_SELF).ru_maxrss after the timed forwards (whole process:
                 Python, torch, dgl, the 12.2 M-parameter model and the inputs included);
    forward    = peak RSS minus the RSS high-water mark just before the first forward.
Inputs: random keypoints in an 800x600 image, random L2-normalised 128-D descriptors, and a
sparse spatial graph (each vertex linked to its nearest neighbours, about 8 edges per vertex on
average), like the AGC graphs the matcher sees. Timings are wall-clock medians.

Usage:  python benchmarks/bench_matcher.py [--sizes 2000 10000] [--repeats 3 1] [--threads 2]
        python benchmarks/bench_matcher.py --start ...   # the untrained start, skip on and off

``--start`` times the descriptor-preserving start (models/matcher_init.py, what ships today)
twice per size: with the attention layers whose update is zero skipped
(``AttentionalPropagation.is_identity``, the default) and with them computed, as before the
skip existed. Same inputs, same process settings, run back to back.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from matching.cli import (OneLineErrorParser, at_least, check_file_flags, check_ranges,  # noqa: E402
                          report_errors, up_to_cores)

IMAGE_SIZE = (800, 600)
NEIGHBOURS = 7         # of each keypoint in the spatial graph: mean degree ~8 once deduplicated
VARIANTS = ("random", "start", "start_noskip")
# The spatial graph's k-nearest-neighbour query needs NEIGHBOURS other keypoints.
RANGES = {"worker": at_least(NEIGHBOURS + 1),
          "threads": up_to_cores()}
LIST_RANGES = {"sizes": at_least(NEIGHBOURS + 1), "repeats": at_least(1)}


class WorkerError(RuntimeError):
    """A size's subprocess failed; the message holds its last stderr line."""


def max_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def spatial_graph(kpts, neighbours: int):
    """Undirected (E, 2) edges, i < j, linking each vertex to its ``neighbours`` nearest ones."""
    import numpy as np
    import torch
    from scipy.spatial import cKDTree

    _, index = cKDTree(kpts.numpy()).query(kpts.numpy(), k=neighbours + 1)
    src = np.repeat(np.arange(len(kpts)), neighbours)
    pairs = np.sort(np.stack([src, index[:, 1:].reshape(-1)], axis=1), axis=1)
    pairs = np.unique(pairs[pairs[:, 0] < pairs[:, 1]], axis=0)
    return torch.from_numpy(pairs).long()


def make_inputs(n: int, seed: int) -> Dict:
    import torch
    from torch.nn import functional as F

    gen = torch.Generator().manual_seed(seed)
    data = {}
    for k in (0, 1):
        kpts = torch.rand(n, 2, generator=gen) * torch.tensor(IMAGE_SIZE, dtype=torch.float32)
        data[f"keypoints{k}"] = kpts
        data[f"descriptors{k}"] = F.normalize(torch.randn(n, 128, generator=gen), dim=1)
        data[f"edges{k}"] = spatial_graph(kpts, neighbours=NEIGHBOURS)
        data[f"image_size{k}"] = IMAGE_SIZE
    return data


def time_module(module, store: List[float]) -> None:
    """Accumulate the wall time of every call of ``module`` into store[-1]."""
    def pre(*_):
        module._bench_start = time.perf_counter()

    def post(*_):
        store[-1] += time.perf_counter() - module._bench_start
    module.register_forward_pre_hook(pre)
    module.register_forward_hook(post)


def build_model(variant: str):
    """'random': a freshly built matcher; 'start': the descriptor-preserving start;
    'start_noskip': the start with its zero attention layers computed anyway."""
    from models.attention import AttentionalPropagation
    from models.gnn_matcher import GNNMatcher
    from models.matcher_init import descriptor_preserving_init_
    model = GNNMatcher()
    if variant != "random":
        descriptor_preserving_init_(model)
    if variant == "start_noskip":
        AttentionalPropagation.is_identity = lambda self: False
    return model.eval()


def worker(n: int, repeats: int, threads: int, warmup: bool, variant: str = "random") -> Dict:
    """Run in the subprocess: build model and inputs, then time ``repeats`` forwards."""
    import torch

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = build_model(variant)
    data = make_inputs(n, seed=n)
    sage_t: List[float] = []
    gnn_t: List[float] = []
    time_module(model.sage, sage_t)
    time_module(model.gnn, gnn_t)
    degree = 2 * data["edges0"].shape[0] / n
    rss_before = max_rss_mb()
    totals = []
    with torch.no_grad():
        for run in range(repeats + int(warmup)):
            sage_t.append(0.0)
            gnn_t.append(0.0)
            start = time.perf_counter()
            out = model(data)
            totals.append(time.perf_counter() - start)
            del out
    skip = int(warmup)
    total, sage, gnn = (statistics.median(x[skip:]) for x in (totals, sage_t, gnn_t))
    return {
        "keypoints": n, "variant": variant, "repeats": repeats, "threads": threads, "mean_degree": round(degree, 2),
        "sage_backend": model.sage.resolve_backend(torch.device("cpu")),
        "median_s": round(total, 3), "sage_s": round(sage, 3), "attention_s": round(gnn, 3),
        "sinkhorn_and_rest_s": round(total - sage - gnn, 3),
        "peak_rss_mb": round(max_rss_mb(), 1),
        "forward_peak_mb": round(max_rss_mb() - rss_before, 1),
    }


def run_size(n: int, repeats: int, threads: int, warmup: bool, variant: str = "random") -> Dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", str(n),
           "--repeats", str(repeats), "--threads", str(threads), "--variant", variant]
    if not warmup:
        cmd.append("--no-warmup")
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:  # its traceback's last line says why (out of memory: none)
        lines = proc.stderr.strip().splitlines() or [f"exit status {proc.returncode}"]
        raise WorkerError(f"the {variant} worker for {n} keypoints failed: {lines[-1]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def parse_args(argv=None) -> argparse.Namespace:
    parser = OneLineErrorParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[2000, 10000],
                        help="keypoints per image")
    parser.add_argument("--repeats", type=int, nargs="+", default=[3, 1],
                        help="timed forwards per size (last value reused for extra sizes)")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--no-warmup", action="store_true",
                        help="skip the untimed first forward (default: warm up for sizes "
                             "< 5000 only, the large size is too slow to run twice)")
    parser.add_argument("--start", action="store_true",
                        help="time the untrained start, with and without the zero-layer skip")
    parser.add_argument("--json", help="also write the results to this file")
    parser.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--variant", default="random", choices=VARIANTS, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    check_ranges(parser, args, RANGES, LIST_RANGES)
    check_file_flags(parser, args, ["json"])      # before the benchmark, not after it
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.worker is not None:
        warm = not args.no_warmup and args.worker < 5000
        print(json.dumps(worker(args.worker, args.repeats[0], args.threads, warm, args.variant)))
        return 0
    return report_errors(lambda: _run(args), errors=(WorkerError,))


def _run(args: argparse.Namespace) -> int:
    results = []
    variants = ["start", "start_noskip"] if args.start else ["random"]
    for i, n in enumerate(args.sizes):
        repeats = args.repeats[min(i, len(args.repeats) - 1)]
        timed = {}
        for variant in variants:
            result = run_size(n, repeats, args.threads, not args.no_warmup, variant)
            results.append(result)
            timed[variant] = result["median_s"]
            report(n, repeats, result)
        if args.start:
            print(f"{n:>6} + {n:<6} kpts | start without / with the skip: "
                  f"{timed['start_noskip'] / timed['start']:.2f}x", flush=True)
    if args.json:
        from common.atomic_files import atomic_write  # not at the top: OpenCV would swell workers' RSS
        atomic_write(args.json, lambda tmp: Path(tmp).write_text(json.dumps(results, indent=2)))
    return 0


def report(n: int, repeats: int, result: Dict) -> None:
    print(f"{n:>6} + {n:<6} kpts {result['variant']:<12} | median {result['median_s']:8.2f} s "
              f"(sage {result['sage_s']:.2f}, attention {result['attention_s']:.2f}, "
              f"sinkhorn+rest {result['sinkhorn_and_rest_s']:.2f}) | "
              f"peak RSS {result['peak_rss_mb']:7.0f} MB, "
              f"forward {result['forward_peak_mb']:7.0f} MB"
              f" | degree {result['mean_degree']}, {result['sage_backend']}, "
              f"{result['threads']} threads, {repeats} runs", flush=True)


if __name__ == "__main__":
    sys.exit(main())

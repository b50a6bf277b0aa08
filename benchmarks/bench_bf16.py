"""Is bfloat16 autocast worth it on this CPU? float32 against bfloat16, same shapes, one run.

Prints the CPU model, whether its flags list native bf16 (AVX512-BF16 / AMX-BF16), and median
wall-clock times of the products the matcher's step is made of:
    mm    (N, 512) @ (512, 512), the shape of a 1x1-conv projection over N keypoints;
    sdpa  scaled_dot_product_attention, 4 heads of 64 over N x N keypoints.
On CPUs without native bf16 the bf16 kernels are emulated: `train.py --bf16` warns there.

Usage:  python benchmarks/bench_bf16.py [--sizes 1024 10000] [--repeats 5] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
from torch.nn import functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from matching.cli import OneLineErrorParser, at_least, check_ranges, up_to_cores  # noqa: E402
from training.distributed import cpu_model, native_cpu_bf16  # noqa: E402

RANGES = {"repeats": at_least(1),
          "threads": up_to_cores()}
LIST_RANGES = {"sizes": at_least(1)}


def median_ms(fn, repeats: int) -> float:
    fn()  # warm-up: first-call allocation and kernel selection
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def products(n: int, dtype: torch.dtype):
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(n, 512, generator=gen).to(dtype)
    w = torch.randn(512, 512, generator=gen).to(dtype)
    q, k, v = (torch.randn(1, 4, n, 64, generator=gen).to(dtype) for _ in range(3))
    return {"mm": lambda: a @ w, "sdpa": lambda: F.scaled_dot_product_attention(q, k, v)}


def parse_args(argv=None) -> argparse.Namespace:
    p = OneLineErrorParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1024, 4096])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    check_ranges(p, args, RANGES, LIST_RANGES)
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"cpu: {cpu_model()}; native bf16 (avx512_bf16/amx_bf16): {native_cpu_bf16()}; "
          f"torch {torch.__version__}, {args.threads} thread(s)")
    print(f"{'op':5} {'N':>6} {'fp32 ms':>10} {'bf16 ms':>10} {'bf16/fp32':>10}")
    for n in args.sizes:
        fp32, bf16 = products(n, torch.float32), products(n, torch.bfloat16)
        for op in fp32:
            t32 = median_ms(fp32[op], args.repeats)
            t16 = median_ms(bf16[op], args.repeats)
            print(f"{op:5} {n:>6} {t32:>10.1f} {t16:>10.1f} {t16 / t32:>10.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

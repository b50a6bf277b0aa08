"""Benchmark the fast AGC against the networkx oracle on real SIFT keypoints.

Prints, per keypoint count: edges, fast time (median of --repeats runs after one
warm-up), oracle time (median of --oracle_repeats), speed-up, peak memory of each and
whether both built the same graph. Memory is the peak resident-set growth of one
call: VmHWM after the call (reset just before it) minus VmRSS then, measured in a
fresh subprocess per (implementation, size), so torch, BLAS and KD-tree buffers count.

    python benchmarks/bench_agc.py                       # astronaut photo, 1600×1200
    python benchmarks/bench_agc.py --image photo.jpg --sizes 2000 10000
    python benchmarks/bench_agc.py --descriptors kpts.npz
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evaluation.cache import load_npz  # noqa: E402
from graph import adaptive_graph  # noqa: E402
from matching.cli import (AGC_RANGES, OneLineErrorParser, at_least, check_ranges,  # noqa: E402
                          report_errors)

RANGES = {**AGC_RANGES, "dim": at_least(1), "repeats": at_least(1),
          "oracle_repeats": at_least(1)}
LIST_RANGES = {"size": at_least(1), "sizes": at_least(1)}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = OneLineErrorParser(
        description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add = parser.add_argument
    add("--image", help="photograph for SIFT (default: scikit-image's astronaut)")
    add("--size", type=int, nargs=2, default=[1600, 1200], metavar=("W", "H"),
        help="resize the image to W×H before detection")
    add("--descriptors", help="npz with keypoints (N,2), descriptors (N,D) and "
        "optional scores (N,); replaces SIFT and the random descriptors")
    add("--sizes", type=int, nargs="+", default=[2000, 5000, 10000],
        help="keypoint counts (the strongest by response)")
    add("--beta", type=float, default=None,
        help="β in pixels (default: 15 at 800 px width, scaled to --size)")
    add("--alpha", type=float, default=2.0, help="α, percentile")
    add("--theta", type=int, default=7, help="θ, minimum component size")
    add("--dim", type=int, default=128, help="random descriptor dimension")
    add("--repeats", type=int, default=5, help="timed runs of the fast path")
    add("--oracle_repeats", type=int, default=1, help="timed runs of the oracle")
    add("--no_memory", action="store_true", help="skip the memory subprocesses")
    add("--_measure", nargs=3, metavar=("NPZ", "IMPL", "N"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    check_ranges(parser, args, RANGES, LIST_RANGES)
    if args.image and args.descriptors:
        parser.error("--descriptors replaces the SIFT keypoints of --image: give one or the other")
    return args


def sift_scene(args: argparse.Namespace) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keypoints (N,2), responses (N,) and random unit descriptors (N,dim)."""
    import cv2

    from matching.io import load_image

    if args.image:
        image = load_image(args.image)  # ImageError (a ValueError): one line naming the file
    else:
        import skimage.data

        image = cv2.cvtColor(skimage.data.astronaut(), cv2.COLOR_RGB2BGR)
    image = cv2.resize(image, tuple(args.size), interpolation=cv2.INTER_LINEAR)
    sift = cv2.SIFT_create(contrastThreshold=0.001, edgeThreshold=80)
    kps = sift.detect(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), None)
    pts = np.array([k.pt for k in kps], dtype=np.float64)
    scores = np.array([k.response for k in kps], dtype=np.float64)
    rng = np.random.default_rng(0)
    desc = rng.standard_normal((len(pts), args.dim)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    return pts, scores, desc


def load_scene(args: argparse.Namespace) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if not args.descriptors:
        return sift_scene(args)
    path = args.descriptors
    if not Path(path).is_file():
        raise ValueError(f"{path}: no such file" if not Path(path).exists() else
                         f"{path} is a folder; give an npz file")
    data = load_npz(Path(path))
    if data is None:
        raise ValueError(f"{path}: not a readable npz file (cut short, or another format)")
    missing = [k for k in ("keypoints", "descriptors") if k not in data]
    if missing:
        raise ValueError(f"{path}: no {' or '.join(missing)} array")
    pts, desc = data["keypoints"], data["descriptors"]
    if "scores" in data:
        scores = data["scores"]
    else:  # keep the file's order
        scores = -np.arange(len(pts), dtype=np.float64)
    n = len(pts)
    if pts.ndim != 2 or pts.shape[1] != 2 or desc.ndim != 2 or len(desc) != n \
            or scores.shape != (n,):
        raise ValueError(f"{path}: keypoints {pts.shape}, descriptors {desc.shape} and scores "
                         f"{scores.shape} are not (N,2), (N,D) and (N,)")
    return pts, scores, desc


def strongest(pts, scores, desc, n):
    order = np.argsort(-scores, kind="stable")[:n]
    return pts[order], desc[order]


def timed(fn, repeats: int) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def proc_status_mb(key: str) -> float:
    """A /proc/self/status memory field (VmRSS, VmHWM) in MB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    raise KeyError(key)


def measure_child(npz: str, impl: str, n: int) -> None:
    """Subprocess entry: one call, print its peak RSS growth in MB as JSON."""
    data = np.load(npz)
    pts, desc = data[f"pts{n}"], data[f"desc{n}"]
    params = dict(beta=float(data["beta"]), alpha=float(data["alpha"]),
                  theta=int(data["theta"]), impl=impl)
    adaptive_graph(pts[:50], desc[:50], **params)  # lazy imports out of the peak
    # Reset the high-water mark (Linux ≥ 4.0) so import-time peaks do not count.
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    before = proc_status_mb("VmRSS")
    adaptive_graph(pts, desc, **params)
    print(json.dumps({"peak_mb": max(0.0, proc_status_mb("VmHWM") - before)}))


def peak_memory(npz: str, impl: str, n: int) -> float:
    cmd = [sys.executable, __file__, "--_measure", npz, impl, str(n)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])["peak_mb"]


def bench_size(args, npz: str, pts, desc, beta: float) -> tuple:
    """One table row for one keypoint count."""
    params = dict(beta=beta, alpha=args.alpha, theta=args.theta)
    adaptive_graph(pts, desc, **params)  # warm-up
    t_fast, fast = timed(lambda: adaptive_graph(pts, desc, **params), args.repeats)
    t_ref, ref = timed(
        lambda: adaptive_graph(pts, desc, impl="reference", **params),
        args.oracle_repeats,
    )
    n = len(pts)
    if args.no_memory:
        mem = ("-", "-")
    else:
        impls = ("fast", "reference")
        mem = tuple(f"{peak_memory(npz, impl, n):.0f}" for impl in impls)
    same = "yes" if fast.same_structure(ref) else "NO"
    return n, fast.num_edges, fast.num_kept, t_fast, t_ref, mem, same


def print_table(rows, args) -> None:
    print(f"\nfast: median of {args.repeats} runs; oracle: median of "
          f"{args.oracle_repeats}; memory: peak RSS growth of one call (subprocess)")
    head = (f"{'N':>6} {'edges':>7} {'kept':>6} {'fast s':>8} {'oracle s':>9} "
            f"{'speed-up':>9} {'fast MB':>8} {'oracle MB':>10}  identical")
    print(head)
    print("-" * len(head))
    for n, e, k, tf, tr, (mf, mr), same in rows:
        print(f"{n:>6} {e:>7} {k:>6} {tf:>8.3f} {tr:>9.3f} {tr / tf:>8.1f}× "
              f"{mf:>8} {mr:>10}  {same}")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args._measure:
        measure_child(args._measure[0], args._measure[1], int(args._measure[2]))
        return 0
    return report_errors(lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    beta = args.beta if args.beta is not None else 15.0 * args.size[0] / 800
    pts_all, scores, desc_all = load_scene(args)
    if not len(pts_all):
        raise ValueError(f"no keypoints in {args.descriptors or 'the image'}: nothing to time")
    print(f"{len(pts_all)} keypoints available; β={beta:g} α={args.alpha:g} "
          f"θ={args.theta}; {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        npz = os.path.join(tmp, "scene.npz")
        arrays = {"beta": beta, "alpha": args.alpha, "theta": args.theta}
        for n in args.sizes:
            pts, desc = strongest(pts_all, scores, desc_all, n)
            arrays[f"pts{len(pts)}"], arrays[f"desc{len(pts)}"] = pts, desc
        np.savez(npz, **arrays)
        for n in args.sizes:
            pts, desc = strongest(pts_all, scores, desc_all, n)
            rows.append(bench_size(args, npz, pts, desc, beta))
    print_table(rows, args)
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

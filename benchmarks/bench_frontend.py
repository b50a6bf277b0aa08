"""Front-end timings: SIFT detection, patch generation and CAR-HyNet descriptors at 2k and 10k
keypoints of a real photograph, and the vectorised patch generator against a per-keypoint
cv2.warpAffine loop implementing the same recipe (same run, same pyramid, same keypoints).

    python benchmarks/bench_frontend.py [--image PHOTO] [--repeats 3] [--skip_descriptors]
    python benchmarks/bench_frontend.py --skip_descriptors --device cuda   # + grid_sample on a GPU
    python benchmarks/bench_frontend.py --batch_sizes 32 128 512            # CAR-HyNet batch size

The GPU row needs only torch, OpenCV and scikit-image (no DGL), so it runs on the lent device
machines as they come.

Default photograph: scikit-image's astronaut, resized to 1600x1200 so that SIFT (contrast 0.001,
edge 80) finds more than 10k keypoints. Times are medians over --repeats runs (wall clock).
"""
from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from features.patches import extract_patches_from_pyramid, extract_patches_loop  # noqa: E402
from features.pyramid import build_pyramid  # noqa: E402
from features.sift import detect_sift  # noqa: E402
from matching.cli import (OneLineErrorParser, at_least, check_ranges, device_error,  # noqa: E402
                          report_errors)
from matching.io import load_image  # noqa: E402
from models.carhynet import CARHyNet, cpu_inference_layout, describe_patches  # noqa: E402

RANGES = {"repeats": at_least(1)}
LIST_RANGES = {"batch_sizes": at_least(1)}


def median_time(fn, repeats: int):
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def load_photo(path: str | None) -> np.ndarray:
    if path:
        return load_image(path)  # ImageError (a ValueError): one line naming the file
    from skimage import data
    img = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)
    return cv2.resize(img, (1600, 1200), interpolation=cv2.INTER_CUBIC)


def parse_args(argv=None) -> argparse.Namespace:
    p = OneLineErrorParser(description=__doc__.split("\n")[0])
    p.add_argument("--image")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--skip_descriptors", action="store_true")
    p.add_argument("--device", help="also time the grid_sample sampler on this torch device "
                   "(e.g. cuda), transfers included, against the same loop")
    p.add_argument("--batch_sizes", type=int, nargs="+", default=[],
                   help="instead: CAR-HyNet ms per patch at these batch sizes (2,048 patches)")
    args = p.parse_args(argv)
    check_ranges(p, args, RANGES, LIST_RANGES)
    # The batch-size table replaces the keypoint table, and with it the --device row and the
    # descriptor column that --skip_descriptors drops.
    if args.batch_sizes and (args.device or args.skip_descriptors):
        p.error("--batch_sizes times CAR-HyNet on the CPU alone: it takes neither --device "
                "nor --skip_descriptors")
    problem = args.device and device_error("device", args.device)
    if problem:
        p.error(problem)
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    return report_errors(lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    img = load_photo(args.image)
    net = CARHyNet().eval()          # timing only: random weights cost the same as trained ones
    if args.batch_sizes:
        batch_size_table(net, img, args.batch_sizes, args.repeats)
        return 0
    print(f"image {img.shape[1]}x{img.shape[0]}, torch threads {torch.get_num_threads()}")
    print("| keypoints | detection s | pyramid s | patches (vectorised) s | patches (loop) s "
          "| loop / vectorised | max abs diff | mean abs diff | descriptors s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for k in (2000, 10000):
        t_det, kpts = median_time(lambda: detect_sift(img, k), args.repeats)
        t_pyr, pyr = median_time(lambda: build_pyramid(img), args.repeats)
        t_vec, fast = median_time(lambda: extract_patches_from_pyramid(pyr, kpts), args.repeats)
        t_loop, slow = median_time(lambda: extract_patches_loop(pyr, kpts), args.repeats)
        diff = np.abs(fast - slow)
        t_desc = float("nan")
        if not args.skip_descriptors:
            t_desc, _ = median_time(lambda: describe_patches(net, fast), args.repeats)
        print(f"| {len(kpts)} | {t_det:.3f} | {t_pyr:.3f} | {t_vec:.3f} | {t_loop:.3f} | "
              f"{t_loop / t_vec:.2f}x | {diff.max():.4f} | {diff.mean():.2e} | {t_desc:.2f} |")
        if args.device:
            device_row(args.device, pyr, kpts, slow, t_loop, args.repeats)
    return 0


def device_row(device: str, pyr, kpts, slow: np.ndarray, t_loop: float, repeats: int) -> None:
    """grid_sample patches on ``device`` (pyramid upload and download included) vs the loop."""
    from features.patches_torch import extract_patches_torch

    def run() -> np.ndarray:
        out = extract_patches_torch(pyr, kpts, device)   # returns numpy: the device has finished
        return out

    run()                                                # warm-up (CUDA context, kernels)
    t_dev, patches = median_time(run, repeats)
    diff = np.abs(patches - slow)
    print(f"|   grid_sample on {device}: {t_dev:.3f} s, loop / grid_sample {t_loop / t_dev:.2f}x, "
          f"max abs diff {diff.max():.4f}, mean {diff.mean():.2e} |")


def batch_size_table(net: CARHyNet, img: np.ndarray, sizes: list[int], repeats: int) -> None:
    """CAR-HyNet inference time per patch for each batch size, same patches, same run: the
    weights as CARHyNet() makes them (NCHW) and in cpu_inference_layout, as load_carhynet
    gives them on the CPU (describe_patches makes every CPU batch channels-last). The layouts
    alternate within each repeat, so that a busy spell of a shared machine falls on both."""
    patches = extract_patches_from_pyramid(build_pyramid(img), detect_sift(img, 2048))
    nets = {"NCHW weights": net,
            "channels-last weights": cpu_inference_layout(copy.deepcopy(net))}
    print(f"{len(patches)} patches, torch threads {torch.get_num_threads()}, median of "
          f"{repeats}")
    print("| batch size | " + " | ".join(f"ms per patch, {name}" for name in nets) + " |")
    print("|---|" + "---|" * len(nets))
    for model in nets.values():
        describe_patches(model, patches[:256])                    # warm-up
    for size in sizes:
        times = {name: [] for name in nets}
        for _ in range(repeats):
            for name, model in nets.items():
                t = time.perf_counter()
                describe_patches(model, patches, batch_size=size)
                times[name].append(time.perf_counter() - t)
        print(f"| {size} | " + " | ".join(f"{1000 * statistics.median(v) / len(patches):.3f}"
                                         for v in times.values()) + " |")


if __name__ == "__main__":
    sys.exit(main())

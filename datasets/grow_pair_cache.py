"""Grow the matcher's cache of training pairs in the background, one complete pair at a time.

    python -m datasets.grow_pair_cache --data ../shared/data/train-photos --cache cache \
        --carhynet_weights weights [--seed 0] [--max_keypoints 1024] [--hours 2]

Why: a matcher training pair costs ~14 s of one core to make here, nearly all of it CAR-HyNet
on 2 x 1,024 patches, while a step that trains only part of the matcher costs a few seconds.
Online pairs are used once and thrown away; this keeps them. It writes the very folder that
``train.py --model gims --pairs cache`` would build (``datasets.pair_cache``: same split,
same key, one homography pair per training image under ``--seed``), but each file is complete
when it appears: SIFT, patches, ground truth and the CAR-HyNet descriptors with their stamp,
written atomically. So a trainer can read the folder while it grows
(``train.py --use_cache FOLDER VALFOLDER``; the matcher validates on the evaluation's own
validation pairs, so the second folder is not read), and the grower stops and resumes at any
pair: a file already holding this network's descriptors is skipped. Another ``--seed`` grows
a second folder of new views of the same images.

Prints the folder, then one line per 25 pairs; exits 0 when the folder is complete or the time
is up, 2 with one line on bad input.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from datasets.errors import DatasetError  # noqa: E402
from datasets.pair_cache import (cache_key, carhynet_fingerprint, describe_record,  # noqa: E402
                                 has_descriptors, pair_record, save_record, write_settings)
from datasets.split import split_images  # noqa: E402
from matching.cli import (OneLineErrorParser, at_least, check_folder_flags,  # noqa: E402
                          check_ranges, one_line_warnings, up_to_cores)


def parse_args(argv=None) -> argparse.Namespace:
    p = OneLineErrorParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="image folder, COCO root or list file")
    p.add_argument("--cache", default="cache", help="cache root (train.py --cache)")
    p.add_argument("--carhynet_weights", default="weights", help="folder with car_hynet.pt")
    p.add_argument("--seed", type=int, default=0,
                   help="homography seed; 0 is the folder train.py --pairs cache builds")
    p.add_argument("--split_seed", type=int, default=0,
                   help="train.py --split_seed (which images are held out: keep 0)")
    p.add_argument("--heldout", type=int, default=200)
    p.add_argument("--val", type=int, default=50)
    p.add_argument("--max_keypoints", type=int, default=1024)
    p.add_argument("--size", nargs=2, type=int, default=[640, 480], metavar=("W", "H"))
    p.add_argument("--no_photometric", action="store_true")
    p.add_argument("--threads", type=int, default=1, help="torch and OpenCV threads")
    p.add_argument("--hours", type=float, default=0.0, help="stop after this long (0: never)")
    p.add_argument("--limit", type=int, default=0, help="only the first N training images")
    args = p.parse_args(argv)
    check_ranges(p, args, RANGES, {"size": at_least(64)})
    check_folder_flags(p, args, ("cache",))
    return args


# As train.py's ranges for the same flags (0 keypoints: all of them).
RANGES = {"seed": at_least(0), "split_seed": at_least(0), "heldout": at_least(0),
          "val": at_least(0), "max_keypoints": at_least(0), "threads": up_to_cores(),
          "hours": at_least(0), "limit": at_least(0)}


def training_paths(args) -> list[Path]:
    """The split's training images, exactly as ``train.py`` lists them."""
    from datasets.images import list_images
    listing = list_images(args.data)
    split = split_images(listing.paths, args.heldout, args.val, args.split_seed)
    return split["train"][: args.limit] if args.limit else split["train"]


def grow(args) -> tuple[Path, int, int]:
    """Fill the folder; returns (folder, pairs written now, pairs complete)."""
    import cv2
    import torch
    from datasets.homographies import TRAIN_PRESET
    from datasets.pairs import HomographyPairDataset
    from models.weights import load_carhynet
    cv2.setNumThreads(args.threads)
    torch.set_num_threads(args.threads)
    paths = training_paths(args)
    if not paths:
        raise DatasetError(f"{args.data}: no training images")
    size, photometric = tuple(args.size), not args.no_photometric
    folder = Path(args.cache) / "train" / cache_key(paths, args.seed, size, args.max_keypoints,
                                                    photometric)
    write_settings(folder, paths, args.seed, size, args.max_keypoints, photometric)
    print(folder, flush=True)
    model = load_carhynet(args.carhynet_weights, "cpu")
    fingerprint = carhynet_fingerprint(args.carhynet_weights)
    dataset = HomographyPairDataset(paths, TRAIN_PRESET, size, photometric=photometric,
                                    seed=args.seed)
    deadline = time.monotonic() + args.hours * 3600 if args.hours > 0 else float("inf")
    written = complete = 0
    start = time.monotonic()
    for index in range(len(paths)):
        target = folder / f"{index:06d}.npz"
        if has_descriptors(target, fingerprint, args.max_keypoints):
            complete += 1
            continue
        if time.monotonic() > deadline:
            break
        record = pair_record(dataset, index, args.max_keypoints)
        save_record(describe_record(record, model, fingerprint,
                                    max_keypoints=args.max_keypoints), target)
        written += 1
        complete += 1
        if written % 25 == 0:
            rate = (time.monotonic() - start) / written
            print(f"{complete}/{len(paths)} pairs ({written} now, {rate:.1f} s a pair)", flush=True)
    return folder, written, complete


def main(argv=None) -> int:
    args = parse_args(argv)
    one_line_warnings()
    try:
        folder, written, complete = grow(args)
    except (DatasetError, OSError, ValueError) as exc:   # OSError: a path it cannot write
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; run the same command again to continue", file=sys.stderr)
        return 130
    print(f"{folder}: {complete} complete pairs ({written} written now)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

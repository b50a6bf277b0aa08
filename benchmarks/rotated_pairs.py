"""A pair list whose image 1 is also turned about its centre: are the methods rotation-invariant?

    python evaluate.py --set heldout --data_root ../shared/data/train-photos --num_pairs 100 \
        --max_keypoints 1024 --output outputs/h1024            # writes the drawn pair list
    python benchmarks/rotated_pairs.py --pairs outputs/h1024/pairs_heldout_seed0.txt \
        --data_root ../shared/data/train-photos --first 30 --degrees 180 \
        --output outputs/pairs_rot180.txt
    python evaluate.py --set heldout --data_root ../shared/data/train-photos \
        --pairs outputs/pairs_rot180.txt --max_keypoints 1024 --output outputs/h1024_rot180

A pair list holds, per image, the H that makes image 1 from image 0 in the original image's
pixels (evaluation/pairlists.py). Turning image 1 by an angle about the centre of its frame
(which keeps the original image's size) is H' = R H, R the turn about ((W - 1) / 2, (H - 1) / 2)
in pixel-centre coordinates. The evaluation then warps and resizes as for any pair. Image 1's
frame stays W x H: a quarter turn of a landscape image loses its sides, and the 800x600 resize
(aspect not kept) adds an anisotropic scaling, so a quarter turn is a harder pair, not only a
rotation; a half turn is a rotation only.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from datasets.homographies import about_centre, rotation_2x2  # noqa: E402
from datasets.images import read_image  # noqa: E402
from evaluation.pairlists import PairEntry, read_pair_list, write_pair_list  # noqa: E402
from matching.cli import OneLineErrorParser, at_least, check_ranges, report_errors  # noqa: E402

RANGES = {"first": at_least(1),
          "degrees": (lambda v: -360 <= v <= 360, "in [-360, 360]")}


def turn_about_centre(width: int, height: int, degrees: float) -> np.ndarray:
    """(3, 3) the turn by ``degrees`` (counter-clockwise on the screen, y pointing down) about
    the centre of a width x height frame, in pixel-centre coordinates."""
    # y points down, so a counter-clockwise turn on the screen turns from x away from y
    return about_centre(rotation_2x2(-math.radians(degrees)), (width - 1) / 2.0,
                        (height - 1) / 2.0)


def turned(entries: list[PairEntry], sizes: dict[str, tuple[int, int]],
           degrees: float) -> list[PairEntry]:
    """The same pairs with image 1 turned: H' = R H, R about the centre of each image's frame
    (``sizes``: name -> (width, height) of the original image)."""
    out = []
    for e in entries:
        H = turn_about_centre(*sizes[e.name], degrees) @ e.H
        out.append(PairEntry(e.name, H / H[2, 2]))
    return out


def parse_args(argv=None):
    p = OneLineErrorParser(description=__doc__.split("\n")[0])
    p.add_argument("--pairs", required=True, help="a pair list (evaluate.py writes the drawn one)")
    p.add_argument("--data_root", required=True, help="the folder its image names are in")
    p.add_argument("--degrees", type=float, required=True, help="turn of image 1 (180, 90, ...)")
    p.add_argument("--first", type=int, default=None, help="keep the first N pairs only")
    p.add_argument("--output", required=True, help="the turned pair list to write")
    args = p.parse_args(argv)
    check_ranges(p, args, RANGES)
    if Path(args.output).resolve() == Path(args.pairs).resolve():
        p.error("--output is the --pairs file: give another name")
    return args


def run(args) -> int:
    entries = read_pair_list(args.pairs)[:args.first]
    root = Path(args.data_root)
    if not root.is_dir():
        raise ValueError(f"--data_root {root} is not a folder")
    sizes = {}
    for e in entries:
        h, w = read_image(root / e.name).shape[:2]
        sizes[e.name] = (w, h)
    write_pair_list(args.output, turned(entries, sizes, args.degrees))
    print(f"wrote {args.output}: {len(entries)} pairs, image 1 turned by {args.degrees:g} degrees")
    return 0


def main(argv=None) -> int:
    args = parse_args(argv)
    return report_errors(lambda: run(args), (ValueError, OSError))


if __name__ == "__main__":
    sys.exit(main())

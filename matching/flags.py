"""The matching flags that match.py and evaluate.py share, defined once so that a flag means the
same in both: the weights, the ratio test, AGC's β/α/θ, the GNN's threshold and dustbin, and the
homography fit.

    add_match_flags(parser_or_group)        # --weights, --ratio, ... --refine
    check_match_flags(parser, args)         # one-line usage error (exit 2) before any work
    options = match_options(args, method="gims", max_keypoints=2048, device="cpu")

Each script keeps the flags whose meaning differs between them: --max_keypoints (match.py's
default depends on the demo), --device (evaluate.py has "auto") and --ransac_seed (evaluate.py's
measure of RANSAC's luck).
"""
from __future__ import annotations

import argparse
import math

from matching.cli import AGC_RANGES, above, check_ranges
from matching.nndr import DEFAULT_RATIO
from matching.pipeline import MatchOptions
from matching.ransac import DEFAULT_ESTIMATOR, ESTIMATORS, RANSAC_THRESHOLD

# The ranges MatchOptions.validate holds these settings to, checked on the flags so that the
# message names the flag and comes before the first picture is read.
MATCH_RANGES = {
    "ratio": (lambda v: 0 < v <= 1, "in (0, 1]"),
    "ransac_threshold": (lambda v: 0 < v < math.inf, "> 0 and finite"),
    "refit_px": above(0),
    # a threshold of 1 or more keeps no match at all (the probabilities are below 1)
    "match_threshold": (lambda v: 0 <= v < 1, "in [0, 1)"),
    **AGC_RANGES,
}


def add_match_flags(g: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """Add the shared matching flags to a parser or an argument group."""
    g.add_argument("--weights", help="folder with the weight files: this project's car_hynet.pt "
                   "and gims_matcher.pt, or the authors' car_hynet.pth and gims_minloss_L.pt "
                   "(default: weights/)")
    g.add_argument("--trust_checkpoint", action="store_true",
                   help="allow a full unpickle of a weight file the safe loader refuses (it can "
                        "run code from the file: only for files you trust)")
    g.add_argument("--ratio", type=float, default=DEFAULT_RATIO,
                   help=f"ssn/scn: Lowe's ratio test, the nearest neighbour's distance below "
                        f"this fraction of the second's (default {DEFAULT_RATIO:g})")
    g.add_argument("--mutual", action="store_true", help="ssn/scn: mutual nearest neighbours only")
    g.add_argument("--beta", type=float, default=MatchOptions.beta,
                   help=f"AGC radius β in px (default {MatchOptions.beta:g}, the paper's)")
    g.add_argument("--alpha", type=float, default=MatchOptions.alpha,
                   help=f"AGC percentile α (default {MatchOptions.alpha:g}, the paper's)")
    g.add_argument("--theta", type=int, default=MatchOptions.theta,
                   help=f"AGC minimum subgraph size θ (default {MatchOptions.theta}, the paper's)")
    g.add_argument("--match_threshold", type=float,
                   help="gims/dgims: match confidence threshold (default: the weights' own)")
    g.add_argument("--size_dustbin", type=float, nargs=2, metavar=("SLOPE", "FROM"),
                   help="gims/dgims: keypoint i's dustbin score + SLOPE x max(0, log2(size_i / "
                        "FROM)) for its SIFT size in px (default: the weights' own; 0 8 is the "
                        "paper's single dustbin score)")
    g.add_argument("--estimator", default=DEFAULT_ESTIMATOR, choices=tuple(ESTIMATORS),
                   help="robust homography fit (default ransac: OpenCV's RANSAC, the paper's; "
                        "lo-ransac, gc-ransac, magsac: OpenCV's USAC estimators)")
    g.add_argument("--ransac_threshold", type=float, default=RANSAC_THRESHOLD, metavar="PX",
                   help=f"inlier threshold of the homography fit in px (default "
                        f"{RANSAC_THRESHOLD:g}, the paper's; glue-factory's HPatches rows use "
                        f"others)")
    g.add_argument("--refit_px", type=float,
                   help="after RANSAC, refit H twice on its inliers within this many px of the "
                        "estimate (default: off, OpenCV's fit as the paper's protocol)")
    g.add_argument("--refine", action="store_true",
                   help="after RANSAC, move each match's image-1 point to its sub-pixel fit of "
                        "image 0's patch, then RANSAC again (default: off, the paper's pipeline)")


def check_match_flags(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """p.error (one line, exit 2) on a shared matching flag outside its range."""
    check_ranges(p, args, MATCH_RANGES)
    if args.size_dustbin is not None:
        from models.gnn_matcher import check_size_dustbin
        try:
            check_size_dustbin(args.size_dustbin)
        except ValueError as exc:
            p.error(f"--{exc}")       # "--size_dustbin needs slope >= 0 ..."


def match_options(args: argparse.Namespace, **fields) -> MatchOptions:
    """The validated MatchOptions of the shared flags in ``args``; ``fields`` sets the others
    (method, max_keypoints, resize, device, ransac_seed)."""
    opts = MatchOptions(ratio=args.ratio, mutual=args.mutual, beta=args.beta, alpha=args.alpha,
                        theta=args.theta, match_threshold=args.match_threshold,
                        size_dustbin=tuple(args.size_dustbin) if args.size_dustbin else None,
                        estimator=args.estimator, ransac_threshold=args.ransac_threshold,
                        refit_px=args.refit_px, refine=args.refine, **fields)
    opts.validate()
    return opts

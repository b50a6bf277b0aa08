"""Match two images with GIMS or a baseline, print a summary, save the matches.

    python match.py                                   # demo on a built-in pair
    python match.py a.jpg b.jpg                       # the same as --image0 a.jpg --image1 b.jpg
    python match.py --image0 a.jpg --image1 b.jpg --method gims --output out.npz --viz out.png
    python match.py --pairs pairs.txt --input_dir images/ --output_dir out/ [--pictures] [--hloc]
    python match.py --video clip.mp4 --output_video matches.mp4 [--image0 reference.png]

The npz holds keypoints0 (N,2), keypoints1 (M,2) in the input images' pixels, matches (N,)
(index into keypoints1 or -1), match_confidence (N,), homography (3,3; NaN if none), inliers (N,)
and, for gims/dgims, the graphs (edges0/1 in keypoint indices, kept0/1). With --refine it also
holds refined1 (N,2): each match's image-1 end after the sub-pixel fit (NaN where unmatched).
With --pairs, every pair of a pairs file is matched into --output_dir (matching/batch.py);
--hloc adds features.h5 / matches.h5 in hloc's layout. --onnx FILE runs the GNN matcher that
export_onnx.py wrote, in onnxruntime. --video FILE_OR_FOLDER --output_video OUT.mp4 matches a
reference (--image0, or the first frame) against every frame (matching/video.py). Pictures: --viz (RANSAC inliers, or every match by its
confidence with --viz_by confidence), --warp_viz (image 0 warped by H onto image 1), --graph_viz.
"""
from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import torch

os.environ.setdefault("DGLBACKEND", "pytorch")

from datasets.ground_truth import correct_ends  # noqa: E402
from evaluation.metrics import corner_error  # noqa: E402
from matching.cli import (OneLineErrorParser, at_least, check_file_flags,  # noqa: E402
                          check_folder_flags, check_ranges, device_error, nearest_existing,
                          report_errors, same_file_error, unwritable_folder_error, up_to_cores)
from common.atomic_files import save_npz  # noqa: E402
from matching.flags import add_match_flags, check_match_flags, match_options  # noqa: E402
from matching.io import (MAX_RESIZE, MAX_SIDE, MIN_SIDE, SIDE_RANGE, ImageError,  # noqa: E402
                         load_image, save_image)
from matching.pipeline import METHODS, MatchResult, Matcher  # noqa: E402
from matching.ransac import THIN_INLIERS, inlier_spread  # noqa: E402
from matching.viz import VIZ_STYLES, draw_result, warp_overlay  # noqa: E402
from models.reference_checkpoints import weights_lines  # noqa: E402
from models.weights import PairingWarning  # noqa: E402

DEMO_DIR = Path("outputs")
DEMO_KEYPOINTS = 2048
VIZ_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")  # OpenCV
GRAPH_VIZ_SUFFIXES = (".png", ".jpg", ".jpeg", ".pdf", ".svg")  # matplotlib
# A known homography for the demo: rotation, zoom, shear and a little perspective.
DEMO_H = np.array([[1.05, -0.38, 140.0], [0.33, 1.02, -90.0], [2.0e-4, -1.5e-4, 1.0]])


def parse_args(argv=None) -> argparse.Namespace:
    p = OneLineErrorParser(description=__doc__.split("\n")[0])
    p.add_argument("images", nargs="*", metavar="IMAGE",
                   help="the two images to match (short for --image0 A --image1 B)")
    p.add_argument("--image0", help="first image (omit both images for the demo)")
    p.add_argument("--image1", help="second image")
    p.add_argument("--pairs", help="a pairs file: two image paths per line (matching/batch.py); "
                   "writes OUTPUT_DIR/<stem0>_<stem1>_matches.npz per pair")
    p.add_argument("--input_dir", help="--pairs: the folder its paths are relative to "
                   "(default: the pairs file's folder)")
    p.add_argument("--output_dir", help="--pairs: where the per-pair outputs go")
    p.add_argument("--pictures", action="store_true",
                   help="--pairs: also write <stem0>_<stem1>_matches.png per pair")
    p.add_argument("--overwrite", action="store_true",
                   help="--pairs: redo pairs whose .npz exists (default: skip them)")
    p.add_argument("--hloc", action="store_true",
                   help="--pairs: also write OUTPUT_DIR/features.h5 and matches.h5 in hloc's "
                        "layout, for its COLMAP reconstruction")
    p.add_argument("--video", help="a video file, a folder of frames, a camera's number (0) or "
                   "a stream's URL: match the reference (--image0, default the first frame) "
                   "against every frame (matching/video.py); a camera or stream runs until "
                   "--max_frames or Ctrl-C")
    p.add_argument("--output_video", help="--video: the video of the matches (.mp4/.avi); "
                   "<stem>_frames.csv beside it lists each frame's counts, <stem>_frames.npz "
                   "holds each frame's homography")
    p.add_argument("--every", type=int, default=1, help="--video: match every N-th frame")
    p.add_argument("--max_frames", type=int, default=0,
                   help="--video: stop after this many matched frames (default 0: all)")
    p.add_argument("--method", choices=METHODS, default=None,
                   help="matcher (default gims; the demo picks the best one with weights)")
    p.add_argument("--output", help="write matches to this .npz")
    p.add_argument("--viz", help="write a picture of the matches (.png/.jpg)")
    p.add_argument("--viz_by", choices=VIZ_STYLES, default="inliers",
                   help="--viz, --pictures and --video: inliers (default: RANSAC's inliers as red "
                        "lines, as the paper's figures) or confidence (every match coloured "
                        "by its confidence, blue 0 to red 1)")
    p.add_argument("--max_keypoints", type=int, default=None,
                   help="strongest SIFT keypoints kept; 0 keeps all (default 10000; demo 2048)")
    p.add_argument("--resize", type=int, nargs="+", metavar="PX",
                   help=f"match at this size: W H, or one number for the longer side (up or "
                        f"down, the aspect kept, as SuperGlue's --resize N), {MIN_SIDE} to "
                        f"{MAX_RESIZE} px; coordinates are still reported in input pixels")
    p.add_argument("--max_side", type=int, metavar="PX",
                   help=f"match an input whose longer side is over PX at that size (default "
                        f"{MAX_SIDE}; 0 matches every input at its full size)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--threads", type=int, default=0,
                   help="CPU threads of PyTorch and OpenCV (default 0: one a core); 1 when "
                        "several matches run at once on the same cores")
    add_match_flags(p.add_argument_group("matching settings (evaluate.py takes the same)"))
    p.add_argument("--onnx", metavar="FILE",
                   help="gims/dgims: run the GNN matcher of this ONNX file (python "
                        "export_onnx.py) with onnxruntime instead of PyTorch (CPU)")
    p.add_argument("--graph_viz", help="gims/dgims: write a picture of image0's graph")
    p.add_argument("--warp_viz", help="write image 0 warped by the estimated H onto image 1 "
                                      "(.png/.jpg): a check of H and the fused picture")
    p.add_argument("--debug", action="store_true", help="show full tracebacks")
    args = p.parse_args(argv)
    _take_positional_images(p, args)
    if args.pairs is not None:
        _refuse(p, args, ("image0", "image1", "output", "viz", "graph_viz", "warp_viz"),
                "--pairs writes into --output_dir")
        if not args.output_dir:
            p.error("--pairs needs --output_dir")
        if Path(args.output_dir).is_file():
            p.error(f"--output_dir {args.output_dir} is a file")
        problem = unwritable_folder_error("output_dir", args.output_dir,
                                          nearest_existing(args.output_dir))
        if problem:
            p.error(problem)
    elif args.input_dir or args.output_dir or args.pictures or args.overwrite or args.hloc:
        p.error("--input_dir, --output_dir, --pictures, --overwrite and --hloc go with --pairs")
    if args.video is not None:
        _check_video_args(p, args)
    elif args.output_video or args.every != 1 or args.max_frames:
        p.error("--output_video, --every and --max_frames go with --video")
    elif (args.image0 is None) != (args.image1 is None):
        p.error("give both --image0 and --image1, or neither for the demo")
    check_file_flags(p, args, ("output", "viz", "graph_viz", "warp_viz", "output_video"))
    problem = same_file_error(
        {f: getattr(args, f) for f in ("output", "viz", "graph_viz", "warp_viz", "output_video")},
        {"--image0": args.image0, "--image1": args.image1, "--video": args.video,
         "--pairs": args.pairs})
    if problem:
        p.error(problem)
    check_folder_flags(p, args, ("weights",))
    check_ranges(p, args, RANGES, {"resize": SIDE_RANGE})
    if args.resize is not None and len(args.resize) > 2:
        p.error(f"--resize takes W H or one number (the longer side), not {len(args.resize)}")
    if args.resize is not None and args.max_side is not None:
        p.error("--max_side caps the inputs that --resize does not size; give one of them")
    check_match_flags(p, args)
    if args.output and not args.output.endswith(".npz"):
        p.error("--output must end in .npz")
    # Checked before any work, so that a bad picture name cannot leave the .npz
    # written and the picture missing.
    for flag, allowed in (("viz", VIZ_SUFFIXES), ("graph_viz", GRAPH_VIZ_SUFFIXES),
                          ("warp_viz", VIZ_SUFFIXES)):
        path = getattr(args, flag)
        if path and Path(path).suffix.lower() not in allowed:
            p.error(f"--{flag} must end in one of {', '.join(allowed)}")
    if args.graph_viz and args.method not in ("gims", "dgims", None):
        p.error("--graph_viz needs --method gims or dgims")
    problem = device_error("device", args.device)
    if problem:
        p.error(problem)
    return args


# The numeric flags' ranges (matching.cli.check_ranges: one line, exit 2, NaN refused too);
# the matching flags have theirs in matching.flags.
RANGES = {"max_keypoints": at_least(0), "threads": up_to_cores(least=0),
          "max_side": (lambda v: v == 0 or v >= MIN_SIDE, f"0 (no cap) or >= {MIN_SIDE}")}


def _take_positional_images(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """``match.py A B`` is ``--image0 A --image1 B``; any other count is a usage error."""
    if not args.images:
        return
    if len(args.images) != 2:
        p.error(f"give two images to match, not {len(args.images)}: match.py A.jpg B.jpg")
    if args.pairs is not None or args.video is not None:
        p.error("two image arguments match one pair; drop them with --pairs or --video")
    if args.image0 is not None or args.image1 is not None:
        p.error("give the images either as two arguments or as --image0/--image1, not both")
    args.image0, args.image1 = args.images


def _refuse(p: argparse.ArgumentParser, args: argparse.Namespace, flags, why: str) -> None:
    """A usage error naming those of ``flags`` that were given, which the mode ignores."""
    given = [f"--{f}" for f in flags if getattr(args, f)]
    if given:
        p.error(f"{why}; drop {', '.join(given)}")


def _check_video_args(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """--video takes a reference (--image0, optional) and writes --output_video only."""
    from matching.video import check_sampling, check_video_output
    _refuse(p, args, ("pairs", "image1", "output", "viz", "graph_viz", "warp_viz"),
            "--video writes --output_video")
    if not args.output_video:
        p.error("--video needs --output_video FILE (.mp4 or .avi)")
    try:
        check_video_output(args.output_video)
        check_sampling(args.every, args.max_frames)
    except ValueError as exc:
        p.error(str(exc))


def demo_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """scikit-image's astronaut photograph and its warp by DEMO_H."""
    from skimage import data
    image0 = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)
    h, w = image0.shape[:2]
    image1 = cv2.warpPerspective(image0, DEMO_H, (w, h))
    return image0, image1, DEMO_H


def demo_method(weights_dir) -> tuple[str, str]:
    """(method, why) for the demo: gims, the project's method, when its two weight files (this
    project's or the authors') are in the weights folder; else scn when CAR-HyNet's is; else
    ssn. ``why`` is printed, so a demo that could not run gims says so instead of quietly
    showing another method."""
    from models.weights import WEIGHT_FILES, WeightsNotFoundError, weights_folder
    folder = weights_folder(weights_dir)
    if not folder.is_dir():
        # a mistyped --weights ran SIFT and exited 0, as if the folder held no weights
        raise WeightsNotFoundError(f"--weights {folder}: no such folder")
    for kind, method, what in (("carhynet", "ssn", "SIFT"), ("gnn", "scn", "CAR-HyNet")):
        if not any((folder / name).is_file() for name in WEIGHT_FILES[kind]):
            return method, f"no {WEIGHT_FILES[kind][0]} in {folder}, so {what} + ratio test"
    return "gims", f"weights from {folder}"


# A homography from fewer inliers than this is flagged in the summary. Six pairs of unrelated
# training photographs gave SIFT + ratio test 5-15 chance inliers (five of them under 12) at
# the default 10,000 keypoints; 12 is also evaluate.py's --min_matches (the reference's).
FEW_INLIERS = 12


def inlier_ends_spread(result: MatchResult) -> float:
    """matching.ransac.inlier_spread of the inliers' two ends (NaN under four inliers)."""
    rows = np.flatnonzero(result.inliers)
    return inlier_spread(result.keypoints0[rows], result.endpoints1[rows])


def summary(result: MatchResult, true_H=None, size0=None) -> list[str]:
    """Printed lines; with the true H (the demo) also the GT-correct matches and, given image
    0's (W, H), the estimate's mean corner error."""
    lines = [f"method {result.method}: {len(result.keypoints0)} + {len(result.keypoints1)} keypoints, "
             f"{result.num_matches} matches, {result.num_inliers} RANSAC inliers"]
    if result.H is None:
        lines.append("homography: none (RANSAC found no consistent set of matches)")
    elif result.num_inliers < FEW_INLIERS:
        lines.append(f"homography: from only {result.num_inliers} inliers, likely wrong "
                     f"(do the images overlap?)")
    elif (spread := inlier_ends_spread(result)) < THIN_INLIERS:
        lines.append(f"homography: its inliers lie near one line (width {spread:.3f} of their "
                     f"length), so it is ill-determined across that line")
    if true_H is not None:
        correct = correct_ends(result.keypoints0, result.endpoints1, true_H)
        lines.append(f"correct matches under the true homography (<3 px): {int(correct.sum())}")
        if size0 is not None:
            err = corner_error(result.H, true_H, *size0)
            lines.append(f"homography: mean corner error {err:.2f} px against the true one")
    if result.graph0 is not None:
        g0, g1 = result.graph0, result.graph1
        lines.append(f"graphs: {g0.num_kept}/{g0.num_points} and {g1.num_kept}/{g1.num_points} "
                     f"vertices kept, {g0.num_edges} and {g1.num_edges} edges")
    stages = ", ".join(f"{k} {v:.2f}s" for k, v in result.timings.items())
    lines.append(f"time: {stages}")
    return lines


def use_threads(count: int) -> None:
    """Run PyTorch and OpenCV on ``count`` threads (0: leave their default, one a core).

    Why a flag: PyTorch's OpenMP threads spin while they wait for each other, so two demos at
    once on two cores took 22.7 s for both with two threads each against 13.6 s with one
    (medians of three rounds, session 55)."""
    if count:
        torch.set_num_threads(count)
        cv2.setNumThreads(count)


def run(args: argparse.Namespace) -> int:
    use_threads(args.threads)
    true_H = None
    if args.pairs is not None:
        return run_pairs(args)
    if args.video is not None:
        return run_video(args)
    if args.image0 is None:
        image0, image1, true_H = demo_pair()
        method, why = (args.method, "as asked") if args.method else demo_method(args.weights)
        if args.graph_viz and method not in ("gims", "dgims"):
            raise ValueError(f"--graph_viz needs a graph method, but the demo runs {method} "
                             f"({why}); pass --method gims or dgims")
        args.viz = args.viz or str(DEMO_DIR / "demo_matches.png")
        args.output = args.output or str(DEMO_DIR / "demo_matches.npz")
        # CAR-HyNet costs ~1.7 ms per keypoint on this project's 2-core CPU: keep the demo short.
        args.max_keypoints = DEMO_KEYPOINTS if args.max_keypoints is None else args.max_keypoints
        print(f"demo: scikit-image 'astronaut' and its warp by a known homography, method {method} "
              f"({why}), up to {args.max_keypoints} keypoints")
    else:
        image0, image1 = load_image(args.image0), load_image(args.image1)
        method = args.method or "gims"
    matcher = make_matcher(args, method)
    result = matcher.match(image0, image1)
    for note in result.notices:
        print(f"notice: {note}")
    lines = summary(result, true_H, (image0.shape[1], image0.shape[0]))
    print("\n".join(lines))
    if args.output:
        save_npz(args.output, **result.arrays(), settings=np.array(matcher.settings_json()))
        print(f"wrote {args.output}")
    if args.viz:
        label = [f"{method.upper()}: {result.num_inliers} inliers / {result.num_matches} matches",
                 f"keypoints {len(result.keypoints0)} / {len(result.keypoints1)}"]
        picture = draw_result(result, image0, image1, label, args.viz_by)
        save_image(args.viz, picture)
        print(f"wrote {args.viz}")
    if args.warp_viz:
        save_image(args.warp_viz, warp_overlay(image0, image1, result.H))
        print(f"wrote {args.warp_viz}")
    if args.graph_viz and result.graph0 is not None:
        from graph.draw import draw_graph
        g = result.graph0
        draw_graph(image0, result.keypoints0, g, args.graph_viz,
                   title=f"{method} graph of image0: {g.num_kept} of {g.num_points} keypoints "
                         f"kept (red; removed: white rings), {g.num_edges} edges (cyan)")
        print(f"wrote {args.graph_viz}")
    return 0


def make_matcher(args: argparse.Namespace, method: str) -> Matcher:
    """The Matcher the flags describe; prints which weight files it loaded."""
    if args.max_keypoints is None:
        args.max_keypoints = 10_000
    resize = args.resize                 # None, [N] (the longer side) or [W, H]
    if resize is not None:
        resize = resize[0] if len(resize) == 1 else tuple(resize)
    opts = match_options(args, method=method, max_keypoints=args.max_keypoints,
                         resize=resize, device=args.device,
                         max_side=MAX_SIDE if args.max_side is None else args.max_side)
    with warnings.catch_warnings():   # weights_lines prints the pairing warning as one line
        warnings.simplefilter("ignore", PairingWarning)
        matcher = Matcher(opts, gnn=onnx_matcher(args.onnx, method), weights_dir=args.weights,
                          trust_checkpoint=args.trust_checkpoint)
    for line in weights_lines(matcher.carhynet, matcher.gnn, args.match_threshold,
                              args.beta, args.alpha, args.theta):
        print(line)
    return matcher


def onnx_matcher(path: str | None, method: str):
    """The --onnx file's matcher (onnxruntime), or None to load gims_matcher.pt."""
    if path is None:
        return None
    if method not in ("gims", "dgims"):
        raise ValueError(f"--onnx runs the GNN matcher: use it with --method gims or dgims, "
                         f"not {method}")
    from models.onnx_export import OnnxGNNMatcher
    return OnnxGNNMatcher(path)


def run_pairs(args: argparse.Namespace) -> int:
    """Every pair of --pairs into --output_dir; exit 1 when a pair raised an exception (a bug),
    else 2 when a pair failed for its input (the others are written either way), else 0."""
    from matching.batch import match_batch, read_pairs_file
    jobs = read_pairs_file(args.pairs, args.input_dir)
    matcher = make_matcher(args, args.method or "gims")
    done = match_batch(matcher, jobs, args.output_dir, args.pictures, args.overwrite,
                       hloc=args.hloc, picture_style=args.viz_by)
    print(f"{len(jobs)} pairs: {done.matched} matched, {done.skipped} skipped (their .npz "
          f"exists), {done.failed} failed" + (f", {done.errors} raised an exception"
                                               if done.errors else "")
          + f"; wrote {Path(args.output_dir) / 'matches.csv'}")
    if done.hloc_pairs is not None:
        print(f"wrote {Path(args.output_dir) / 'features.h5'} and matches.h5 "
              f"({done.hloc_pairs} pairs, hloc's layout)")
    listed = Path(args.output_dir) / 'matches.csv'
    if done.errors:
        print(f"error: {done.errors} of {len(jobs)} pairs raised an exception, a bug to report "
              f"(listed in {listed}, status 'error'); the other pairs were written",
              file=sys.stderr)
        return 1
    if done.failed:
        print(f"error: {done.failed} of {len(jobs)} pairs failed (listed in {listed})",
              file=sys.stderr)
        return 2
    return 0


def run_video(args: argparse.Namespace) -> int:
    """The reference against every frame of --video, into --output_video."""
    from matching.video import match_video
    reference = load_image(args.image0) if args.image0 else None
    matcher = make_matcher(args, args.method or "gims")
    done = match_video(matcher, args.video, args.output_video, reference, args.every,
                       args.max_frames, args.viz_by)
    few = sum(r["homography"] and r["inliers"] < FEW_INLIERS for r in done.rows)
    print(f"{done.frames} frames matched, {done.with_homography} with a homography"
          + (f" ({few} of them from fewer than {FEW_INLIERS} inliers, likely wrong)" if few else "")
          + f"; wrote {args.output_video}, {done.csv_path} and {done.npz_path}")
    if done.unreadable:
        print(f"error: {len(done.unreadable)} frame(s) could not be read and were skipped "
              f"(frame {', '.join(map(str, done.unreadable))})", file=sys.stderr)
        return 2
    return 0


def main(argv=None) -> int:
    args = parse_args(argv)
    # timeout's or a scheduler's SIGTERM takes the Ctrl-C path, which removes temporaries
    from common.interrupt import sigterm_as_interrupt
    sigterm_as_interrupt()
    return report_errors(lambda: run(args), (ImageError, RuntimeError), debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())

"""How much does a trained matcher's position encoder respond to the keypoint-size input?

    python benchmarks/encoder_size_response.py runs/s24_scale_k/last.pt [--sizes 3 16 32 64]

For a matcher with ``keypoint_inputs='xy_scale'`` (docs/DEVIATIONS.md M19) the position
encoder reads (x, y, log2(size / 8 px)). Its output is added to the tiled descriptor, whose norm
is sqrt(2) = 1.41 (two copies of a unit vector). Printed, over 500 random normalised positions
(eval mode, BatchNorm running statistics):

* |kenc(x, y, 0)|: the encoder's output for a mid-sized (8 px) keypoint;
* for each size s: |kenc(x, y, log2(s / 8)) - kenc(x, y, 0)|, the part of the output that the
  size decides.

An encoder that responds by a few thousandths cannot move a matching score: the scores are
(s^2 / 16) <f_i, f_j> with f of norm ~1.41. The argument is a run's checkpoint (``last.pt``,
``best.pt``, ``stepN.pt``) or an exported ``gims_matcher.pt``.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from matching.cli import OneLineErrorParser, check_ranges  # noqa: E402

POSITIONS = 500
# A size of 0, below, NaN or inf has no log2 to feed the encoder (NaN fails the test).
LIST_RANGES = {"sizes": (lambda v: 0 < v < math.inf, "> 0 px and finite")}


def load_matcher(path: Path):
    """(the matcher of a run checkpoint or a weight file in eval mode, the run's step or None);
    ValueError (the project's checkpoint errors) when ``path`` is neither."""
    from models.gnn_matcher import GNNMatcher, load_gnn_matcher, load_matcher_state
    from training import checkpoint
    try:
        ckpt = checkpoint.load(path, "gims")
    except checkpoint.CheckpointError:
        return load_gnn_matcher(path).eval(), None          # an exported weight file, or its error
    state = ckpt.get("model")
    if not isinstance(state, dict):
        raise ValueError(f"{path}: a gims training checkpoint without its 'model' state")
    model = GNNMatcher({"keypoint_inputs": ckpt.get("args", {}).get("keypoint_inputs", "xy")})
    load_matcher_state(model, state, path)
    return model.eval(), ckpt.get("step")


@torch.no_grad()
def size_response(model, sizes, seed: int = 0) -> tuple[float, dict]:
    """(mean |kenc(x, y, 0)|, {size px: mean |kenc(x, y, log2(size/8)) - kenc(x, y, 0)|})."""
    gen = torch.Generator().manual_seed(seed)
    xy = torch.rand(POSITIONS, 2, generator=gen) - 0.5     # normalised positions lie in ±0.7

    def encode(log_size: float) -> torch.Tensor:
        inputs = torch.cat([xy, torch.full((POSITIONS, 1), log_size)], dim=1)
        return model.kenc(inputs.t().unsqueeze(0))[0].t()    # (POSITIONS, d)

    base = encode(0.0)
    return (float(base.norm(dim=1).mean()),
            {s: float((encode(math.log2(s / 8.0)) - base).norm(dim=1).mean()) for s in sizes})


def main(argv=None) -> int:
    p = OneLineErrorParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--sizes", type=float, nargs="+", default=[3.0, 16.0, 32.0, 64.0],
                   help="SIFT sizes (diameter, px) to probe")
    args = p.parse_args(argv)
    check_ranges(p, args, {}, LIST_RANGES)
    if not args.checkpoint.is_file():
        print(f"error: no checkpoint at {args.checkpoint}", file=sys.stderr)
        return 2
    try:
        model, step = load_matcher(args.checkpoint)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if model.config.keypoint_inputs != "xy_scale":
        print(f"error: {args.checkpoint} is an (x, y) matcher: its position encoder reads no size",
              file=sys.stderr)
        return 2
    base, response = size_response(model, args.sizes)
    print(f"{args.checkpoint}" + (f" (step {step})" if step is not None else ""))
    print(f"|kenc(x, y, 0)| = {base:.4f}  (tiled descriptor: 1.41)")
    for size, value in response.items():
        print(f"size {size:g} px: |kenc - kenc(size 8 px)| = {value:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Weights folders holding the untrained matcher start at other (scale, dustbin) settings.

The shipped ``gims_matcher.pt`` is the descriptor-preserving start (models/matcher_init.py):
log-Sinkhorn over (s^2 / 8) cos of the CAR-HyNet descriptors, with dustbin score b; s = 10 and
b = 1 were chosen on the CAR-HyNet of session 9. This writes, for each requested setting, a
folder ``<out>/s<S>_b<B>/`` with the shipped ``car_hynet.pt`` and the same matcher with only
``final_proj`` (= s I) and ``bin_score`` (= b) changed, so that ``evaluate.py --weights`` can
score each setting on validation pairs like any other weights:

    python benchmarks/start_variants.py --scales 8 10 12 --bins 0 1 2 --out outputs/startgrid
    python evaluate.py --set val --methods dgims --weights outputs/startgrid/s8_b1 ...

Only a start that still is the untrained init can be re-set this way; a trained matcher's
``final_proj`` is no longer s I, and the script refuses it.
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from models.weights import CARHYNET_FILE, GNN_MATCHER_FILE, WEIGHTS_DIR, atomic_torch_save  # noqa: E402


def start_scale(state: dict) -> float:
    """The s of a descriptor-preserving start's ``final_proj`` (s I, bias 0); ValueError if the
    matrix is not a multiple of the identity (a trained matcher)."""
    w = state["final_proj.weight"].float()[..., 0]
    s = float(w[0, 0])
    if not torch.equal(w, s * torch.eye(*w.shape)) or state["final_proj.bias"].abs().max() > 0:
        raise ValueError("final_proj is not s*I: this matcher is not the untrained start")
    return s


def variant(checkpoint: dict, scale: float, bin_score: float) -> dict:
    """A copy of ``checkpoint`` whose start computes (scale^2/8) cos with dustbin bin_score."""
    state = dict(checkpoint["model"])
    old = start_scale(state)
    w = state["final_proj.weight"]
    state["final_proj.weight"] = (w.float() * (scale / old)).to(w.dtype)
    state["bin_score"] = torch.full_like(state["bin_score"], bin_score)
    meta = dict(checkpoint["meta"], start_variant={"scale": scale, "bin_score": bin_score,
                                                   "from_scale": old})
    return {"config": checkpoint["config"], "model": state, "meta": meta}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--weights", default=str(WEIGHTS_DIR), help="folder of the shipped start")
    p.add_argument("--scales", type=float, nargs="+", required=True)
    p.add_argument("--bins", type=float, nargs="+", required=True)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    src = Path(a.weights)
    checkpoint = torch.load(src / GNN_MATCHER_FILE, map_location="cpu", weights_only=True)
    try:
        start_scale(checkpoint["model"])
    except ValueError as exc:
        print(f"error: {src / GNN_MATCHER_FILE}: {exc}", file=sys.stderr)
        return 2
    for scale in a.scales:
        for b in a.bins:
            folder = Path(a.out) / f"s{scale:g}_b{b:g}"
            folder.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src / CARHYNET_FILE, folder / CARHYNET_FILE)
            atomic_torch_save(variant(checkpoint, scale, b), folder / GNN_MATCHER_FILE)
            print(folder)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""A run's training curves, drawn from its log.jsonl (what TensorBoard shows glue-factory's users).

train.py redraws ``RUN/curves.png`` after every validation; for a run in progress or one
trained before that, draw it with

    python -m training.curves runs/NAME [--output FILE.png]

Left: the training loss of every logged step and its running median. Right: the validation
score at each validation (for the matcher, also its AUC@5 at each candidate match
threshold), the start's score (step 0) as a dashed line, since a run ships
nothing worse than its start, and the best step marked; the CAR-HyNet task also draws SIFT's
top-1 on the same keypoints.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

MEDIAN_WINDOW = 10     # logged steps in the loss's running median


def read_log(path: Path) -> tuple[dict[int, float], dict[int, dict]]:
    """(step -> training loss, step -> validation metrics). A step logged twice (a run resumed
    from a checkpoint older than its last logged step) keeps its last line; a last line without
    its newline is one the run is still writing, and is left out."""
    losses, validations = {}, {}
    lines = Path(path).read_text().split("\n")[:-1]
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}:{number}: not a JSON line ({exc.msg})") from None
        if "validation" in record:
            validations[int(record["step"])] = record["validation"]
        elif "loss" in record:
            losses[int(record["step"])] = float(record["loss"])
    return losses, validations


def running_median(values: np.ndarray, window: int = MEDIAN_WINDOW) -> np.ndarray:
    """(N,) median of each value and the up to ``window - 1`` before it."""
    return np.array([np.median(values[max(0, i - window + 1):i + 1])
                     for i in range(len(values))])


def plot_curves(log_path: Path, png_path: Path) -> Path:
    """Draw ``log_path``'s curves to ``png_path`` (written whole or not at all)."""
    losses, validations = read_log(Path(log_path))
    if not losses and not validations:
        raise ValueError(f"{log_path}: no logged step or validation to draw")
    fig = Figure(figsize=(11, 4.2))
    left, right = fig.subplots(1, 2)
    _loss_panel(left, losses)
    _validation_panel(right, validations)
    fig.suptitle(Path(log_path).parent.name)
    fig.tight_layout()
    png_path = Path(png_path)
    tmp = png_path.with_name(png_path.name + ".tmp")
    fig.savefig(tmp, format="png", dpi=110)
    os.replace(tmp, png_path)
    return png_path


def _loss_panel(ax, losses: dict[int, float]) -> None:
    steps = np.array(sorted(losses))
    values = np.array([losses[s] for s in steps])
    if len(steps):
        ax.plot(steps, values, ".", color="0.7", markersize=3, label="logged steps")
        ax.plot(steps, running_median(values), color="C0",
                label=f"running median of {MEDIAN_WINDOW}")
        ax.legend(fontsize=8)
    _axes(ax, "training loss")


def _validation_panel(ax, validations: dict[int, dict]) -> None:
    steps = sorted(validations)
    scores = [float(validations[s]["score"]) for s in steps]
    if steps:
        ax.plot(steps, scores, "o-", color="C1", label="validation score")
        best = int(np.argmax(scores))
        ax.plot(steps[best], scores[best], "*", color="C3", markersize=14,
                label=f"best: step {steps[best]}, {scores[best]:.4g}")
        if steps[0] == 0:
            ax.axhline(scores[0], color="C1", linestyle="--", linewidth=1,
                       label=f"start (step 0): {scores[0]:.4g}")
        _threshold_lines(ax, steps, validations)
        sift = validations[steps[-1]].get("sift_top1")
        if sift is not None:
            ax.axhline(float(sift), color="0.4", linestyle=":", label=f"SIFT top-1: {sift:.4g}")
        ax.legend(fontsize=8)
    _axes(ax, "validation score (matcher: AUC@5, %; CAR-HyNet: top-1)")


def _axes(ax, ylabel: str) -> None:
    """Whole steps on x; a y range of its own for a flat curve, where matplotlib's autoscale
    gave a ±1e-17 axis under a "1e-17" offset for a run whose every score was 0."""
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.ticklabel_format(axis="y", useOffset=False)
    ys = np.concatenate([np.asarray(line.get_ydata(), float) for line in ax.get_lines()]
                        or [np.zeros(0)])
    ys = ys[np.isfinite(ys)]
    if len(ys) and np.ptp(ys) < 1e-9:
        pad = max(0.05 * abs(float(ys[0])), 0.01)
        ax.set_ylim(float(ys[0]) - pad, float(ys[0]) + pad)
    ax.grid(alpha=0.3)


def _threshold_lines(ax, steps: list[int], validations: dict[int, dict]) -> None:
    """The matcher's AUC@5 at each candidate match threshold (its score takes the best one)."""
    names = sorted({name for s in steps for name in validations[s].get("by_threshold", {})},
                   key=lambda name: float(name.lstrip("t")))
    for k, name in enumerate(names):
        at = [(s, validations[s]["by_threshold"][name]["auc5"]) for s in steps
              if name in validations[s].get("by_threshold", {})]
        ax.plot(*zip(*at), ".-", linewidth=0.8, markersize=4, color=f"C{4 + k % 6}",
                label=f"AUC@5 at threshold {name.lstrip('t')}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Draw a training run's curves from its log.")
    parser.add_argument("run", type=Path, help="the run's folder (train.py --output)")
    parser.add_argument("--output", type=Path, help="picture to write (default RUN/curves.png)")
    args = parser.parse_args(argv)
    log = args.run / "log.jsonl"
    try:
        if not log.is_file():
            raise FileNotFoundError(f"{log}: no such log (is {args.run} a train.py --output?)")
        print(f"wrote {plot_curves(log, args.output or args.run / 'curves.png')}")
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Match pictures as in the paper's figures: the two images side by side, correct
(RANSAC-inlier) matches as red lines, and the counts written on the picture; and, where the
true homography is known, every match coloured by its error (``draw_match_errors``)."""
from __future__ import annotations

import cv2
import numpy as np

RED, GREEN, BLUE, BLACK, WHITE = (0, 0, 255), (0, 200, 0), (255, 0, 0), (0, 0, 0), (255, 255, 255)
ORANGE = (0, 150, 255)


def side_by_side(image0: np.ndarray, image1: np.ndarray, gap: int = 10) -> tuple[np.ndarray, int]:
    """(H,W0+gap+W1,3) canvas and the x offset of image1."""
    h = max(image0.shape[0], image1.shape[0])
    canvas = np.full((h, image0.shape[1] + gap + image1.shape[1], 3), 255, np.uint8)
    canvas[:image0.shape[0], :image0.shape[1]] = image0
    off = image0.shape[1] + gap
    canvas[:image1.shape[0], off:off + image1.shape[1]] = image1
    return canvas, off


def _spread(idx: np.ndarray, max_lines: int) -> np.ndarray:
    """At most ``max_lines`` of ``idx``, evenly spread over it: the picture stays readable and
    its label gives the counts (``_drawn_note`` says when lines were left out)."""
    if len(idx) > max_lines:
        idx = idx[np.linspace(0, len(idx) - 1, max_lines).astype(int)]
    return idx


def _drawn_note(shown: int, total: int) -> list[str]:
    """A label line when fewer lines are drawn than there are matches, else none."""
    return [f"{shown} of {total} lines drawn, evenly spread"] if shown < total else []


def _ends(p0, p1, off: int) -> tuple[tuple[int, int], tuple[int, int]]:
    """A match's two ends in canvas pixels: image 0's point, image 1's shifted by ``off``."""
    return ((int(round(p0[0])), int(round(p0[1]))),
            (int(round(p1[0])) + off, int(round(p1[1]))))


def draw_matches(image0: np.ndarray, image1: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray,
                 matches: np.ndarray, inliers: np.ndarray, lines: list[str],
                 max_lines: int = 400) -> np.ndarray:
    """Draw inlier matches (image0 index i -> image1 index matches[i], inliers[i] True).

    kpts0 (N,2), kpts1 (M,2) in the images' pixels; lines: text rows for the label box.
    """
    canvas, off = side_by_side(image0, image1)
    every = np.flatnonzero(inliers & (matches >= 0))
    shown = _spread(every, max_lines)
    for i in shown:
        p, q = _ends(kpts0[i], kpts1[matches[i]], off)
        cv2.line(canvas, p, q, RED, 1, cv2.LINE_AA)
        cv2.circle(canvas, p, 2, GREEN, -1, cv2.LINE_AA)
        cv2.circle(canvas, q, 2, BLUE, -1, cv2.LINE_AA)
    _label(canvas, lines + _drawn_note(len(shown), len(every)))
    return canvas


def draw_match_errors(image0: np.ndarray, image1: np.ndarray, kpts0: np.ndarray,
                      ends1: np.ndarray, errors: np.ndarray, lines: list[str],
                      bands: tuple[float, float] = (1.0, 3.0), max_lines: int = 600) -> np.ndarray:
    """Every match coloured by its error under the true H, as evaluation viewers do: green
    below bands[0] px, orange up to bands[1], red beyond (wrong).

    kpts0 (N,2) image-0 keypoints; ends1 (N,2) each one's matched image-1 point, NaN where
    unmatched; errors (N,) px (NaN where unmatched). Wrong matches are drawn first, so the
    correct ones stay visible on top; at most ``max_lines`` of each colour, evenly spread.
    """
    canvas, off = side_by_side(image0, image1)
    matched = np.isfinite(ends1).all(axis=1) & np.isfinite(errors)
    groups = ((RED, matched & (errors >= bands[1])),
              (ORANGE, matched & (errors >= bands[0]) & (errors < bands[1])),
              (GREEN, matched & (errors < bands[0])))
    drawn = 0
    for colour, mask in groups:
        shown = _spread(np.flatnonzero(mask), max_lines)
        drawn += len(shown)
        for i in shown:
            cv2.line(canvas, *_ends(kpts0[i], ends1[i], off), colour, 1, cv2.LINE_AA)
    counts = [int(m.sum()) for _, m in groups]
    _label(canvas, lines + [f"< {bands[0]:g} px {counts[2]}, {bands[0]:g}-{bands[1]:g} px "
                            f"{counts[1]}, >= {bands[1]:g} px {counts[0]} (green/orange/red)"]
           + _drawn_note(drawn, sum(counts)))
    return canvas


def draw_confidence(image0: np.ndarray, image1: np.ndarray, kpts0: np.ndarray,
                    ends1: np.ndarray, confidence: np.ndarray, lines: list[str],
                    max_lines: int = 600) -> np.ndarray:
    """Every output match coloured by its confidence on the jet scale (blue 0 to red 1), as
    SuperGlue's and LightGlue's pictures; the weakest are drawn first, so the strongest stay on
    top, and at most ``max_lines`` spread evenly over the ranks. kpts0 (N,2); ends1 (N,2), NaN
    where unmatched; confidence (N,) in [0, 1]."""
    canvas, off = side_by_side(image0, image1)
    every = np.flatnonzero(np.isfinite(ends1).all(axis=1))
    # evenly by rank, so that every confidence stays in view
    idx = _spread(every[np.argsort(confidence[every], kind="stable")], max_lines)
    if len(idx):     # applyColorMap returns None for no pixels (no match: a blank frame)
        levels = np.clip(np.round(255 * confidence[idx]), 0, 255).astype(np.uint8)
        colours = cv2.applyColorMap(levels.reshape(-1, 1), cv2.COLORMAP_JET).reshape(-1, 3)
        for i, colour in zip(idx, colours):
            cv2.line(canvas, *_ends(kpts0[i], ends1[i], off), tuple(int(c) for c in colour), 1,
                     cv2.LINE_AA)
    _label(canvas, lines + ["colour: confidence, blue 0 to red 1"]
           + _drawn_note(len(idx), len(every)))
    return canvas


def warp_overlay(image0: np.ndarray, image1: np.ndarray, H: np.ndarray | None) -> np.ndarray:
    """Image 0 warped by H (image0 -> image1 pixels) onto image 1, half and half where it
    lands, with image 0's border drawn in green: how far to trust H at a glance, and the
    image fusion users build from it. Without an H, image 1 labelled so."""
    canvas = image1.copy()
    if H is None or not np.isfinite(H).all():
        _label(canvas, ["no homography found"])
        return canvas
    h1, w1 = image1.shape[:2]
    warped = cv2.warpPerspective(image0, H, (w1, h1), flags=cv2.INTER_LINEAR)
    covered = cv2.warpPerspective(np.full(image0.shape[:2], 255, np.uint8), H, (w1, h1),
                                  flags=cv2.INTER_NEAREST) > 0
    canvas[covered] = (0.5 * image1[covered] + 0.5 * warped[covered]).astype(np.uint8)
    h0, w0 = image0.shape[:2]
    border = np.array([[0, 0], [w0 - 1, 0], [w0 - 1, h0 - 1], [0, h0 - 1]], np.float64)
    projected = cv2.perspectiveTransform(border.reshape(-1, 1, 2), H).reshape(-1, 2)
    if np.isfinite(projected).all() and np.abs(projected).max() < 1e6:
        cv2.polylines(canvas, [np.round(projected).astype(np.int32).reshape(-1, 1, 2)], True,
                      GREEN, 2, cv2.LINE_AA)
    _label(canvas, ["image 0 warped by H onto image 1"])
    return canvas


VIZ_STYLES = ("inliers", "confidence")


def draw_result(result, image0: np.ndarray, image1: np.ndarray, lines: list[str],
                style: str = "inliers") -> np.ndarray:
    """A matching.pipeline.MatchResult as a picture: "inliers", the paper's (RANSAC inliers
    as red lines), or "confidence" (every match on the jet scale, ``draw_confidence``)."""
    if style == "inliers":
        return draw_matches(image0, image1, result.keypoints0, result.keypoints1,
                            result.matches, result.inliers, lines)
    if style == "confidence":
        return draw_confidence(image0, image1, result.keypoints0, result.endpoints1,
                               np.asarray(result.match_confidence, np.float64), lines)
    raise ValueError(f"unknown picture style {style!r}; choose one of {', '.join(VIZ_STYLES)}")


LABEL_MIN_SCALE = 0.3     # OpenCV's Hershey font stays readable down to about this


def label_scale(canvas_shape: tuple, lines: list[str]) -> float:
    """Font scale of the label box: grows with the picture's height (0.5 up to 900 px), and
    shrinks so that the box fits the picture's width and a third of its height (from the
    height alone it covered 40 % of a 160x120 pair and ran off a narrow warp picture)."""
    h, w = canvas_shape[:2]
    scale = max(0.5, h / 900)
    width_at_1 = max((cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, 1.0, 1)[0][0] for t in lines),
                     default=0)
    if width_at_1:    # (text width is not quite linear in the scale: 3 % to spare)
        scale = min(scale, 0.97 * (w - 20) / width_at_1)
    if lines:
        scale = min(scale, (h / 3 - 10) / (30 * len(lines)))
    return max(LABEL_MIN_SCALE, scale)


def _label(canvas: np.ndarray, lines: list[str]) -> None:
    scale = label_scale(canvas.shape, lines)
    thick = max(1, int(round(scale * 1.5)))
    step = int(30 * scale)
    width = max((cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)[0][0] for t in lines),
                default=0)
    cv2.rectangle(canvas, (5, 5), (15 + width, 10 + step * len(lines)), WHITE, -1)
    for k, text in enumerate(lines):
        cv2.putText(canvas, text, (10, 5 + step * (k + 1) - int(8 * scale)),
                    cv2.FONT_HERSHEY_SIMPLEX, scale, BLACK, thick, cv2.LINE_AA)

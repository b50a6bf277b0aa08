"""Match pictures: the paper's inlier lines and the error-coloured view."""
from types import SimpleNamespace

import numpy as np
import pytest

from matching.viz import (BLUE, GREEN, ORANGE, RED, draw_confidence, draw_match_errors,
                          draw_matches, draw_result, warp_overlay)


def _has_colour(canvas: np.ndarray, colour) -> bool:
    """Some bright pixel is a shade of ``colour`` (anti-aliased lines on black scale it)."""
    c = np.array(colour, np.float64)
    px = canvas.reshape(-1, 3).astype(np.float64)
    shade = (px @ c) / (c @ c)
    bright = shade > 0.3
    return bool((np.abs(px[bright] - shade[bright, None] * c).max(axis=1) < 12).any())


def test_error_view_colours_each_match_by_its_band_and_skips_the_unmatched():
    image = np.zeros((200, 80, 3), np.uint8)      # lines below the label box (top 40 px)
    kpts0 = np.array([[10.0, 110.0], [20.0, 130.0], [40.0, 150.0], [60.0, 120.0]])
    ends1 = np.array([[10.0, 112.0], [20.0, 170.0], [50.0, 190.0], [np.nan, np.nan]])
    for errors, present, absent in (
            (np.array([0.5, 2.0, 5.0, np.nan]), (GREEN, ORANGE, RED), ()),
            (np.array([0.5, 0.2, 0.9, np.nan]), (GREEN,), (ORANGE, RED))):
        canvas = draw_match_errors(image, image, kpts0, ends1, errors, ["test"])
        assert canvas.shape == (200, 170, 3)
        assert all(_has_colour(canvas, c) for c in present)
        assert not any(_has_colour(canvas, c) for c in absent)


def test_inlier_view_draws_only_inliers():
    image = np.zeros((60, 80, 3), np.uint8)
    kpts = np.array([[10.0, 50.0], [40.0, 40.0]])
    matches = np.array([1, 0])
    none = draw_matches(image, image, kpts, kpts, matches, np.array([False, False]), [])
    one = draw_matches(image, image, kpts, kpts, matches, np.array([True, False]), [])
    assert not _has_colour(none, RED) and _has_colour(one, RED)


def test_confidence_view_runs_blue_to_red_and_skips_the_unmatched():
    image = np.zeros((200, 80, 3), np.uint8)
    kpts0 = np.array([[10.0, 110.0], [40.0, 150.0], [60.0, 120.0]])
    ends1 = np.array([[10.0, 112.0], [50.0, 190.0], [np.nan, np.nan]])
    both = draw_confidence(image, image, kpts0, ends1, np.array([0.0, 1.0, 0.5]), [])
    # jet: 0 is dark blue (128, 0, 0) in BGR, 1 dark red (0, 0, 128)
    assert _has_colour(both, BLUE) and _has_colour(both, RED)
    low = draw_confidence(image, image, kpts0, ends1, np.array([0.0, 0.0, 1.0]), [])
    assert _has_colour(low, BLUE) and not _has_colour(low, RED)   # the 1.0 is unmatched


def test_draw_result_picks_the_style_and_refuses_an_unknown_one():
    image = np.zeros((60, 80, 3), np.uint8)
    kpts = np.array([[10.0, 50.0], [40.0, 40.0]])
    result = SimpleNamespace(keypoints0=kpts, keypoints1=kpts, matches=np.array([1, -1]),
                             inliers=np.array([True, False]),
                             match_confidence=np.array([0.9, 0.0]),
                             endpoints1=np.array([[40.0, 40.0], [np.nan, np.nan]]))
    assert _has_colour(draw_result(result, image, image, [], "inliers"), RED)
    assert draw_result(result, image, image, [], "confidence").shape == (60, 170, 3)
    with pytest.raises(ValueError, match="unknown picture style"):
        draw_result(result, image, image, [], "rainbow")


def test_warp_overlay_blends_where_image0_lands_and_says_when_there_is_no_h():
    image0 = np.full((100, 120, 3), 200, np.uint8)
    image1 = np.zeros((100, 120, 3), np.uint8)
    shift = np.array([[1.0, 0, 60], [0, 1, 0], [0, 0, 1]])     # image 0 lands on the right half
    overlay = warp_overlay(image0, image1, shift)
    assert overlay.shape == image1.shape
    assert overlay[70, 90].tolist() == [100, 100, 100]          # half and half
    assert overlay[70, 30].tolist() == [0, 0, 0]                # not covered: image 1 as it is
    assert _has_colour(overlay, GREEN)                          # image 0's border
    for missing in (None, np.full((3, 3), np.nan)):
        plain = warp_overlay(image0, image1, missing)
        assert plain.shape == image1.shape and plain[70:, :].max() == 0


def test_a_pair_without_matches_is_drawn_in_either_style():
    """applyColorMap returns None for no pixels: a blank frame crashed --viz_by confidence,
    and with it a whole --pairs batch or --video."""
    image = np.zeros((100, 120, 3), np.uint8)
    none = np.full((3, 2), np.nan)
    kpts = np.array([[10.0, 50.0], [40.0, 40.0], [70.0, 60.0]])
    assert draw_confidence(image, image, kpts, none, np.zeros(3), ["0 matches"]).shape == \
        (100, 250, 3)
    assert draw_confidence(image, image, kpts[:0], none[:0], np.zeros(0), []).shape == \
        (100, 250, 3)


def test_a_picture_that_leaves_lines_out_says_so(monkeypatch):
    import matching.viz as viz
    labels = []
    monkeypatch.setattr(viz, "_label", lambda canvas, lines: labels.append(lines))
    image = np.zeros((100, 120, 3), np.uint8)
    kpts = np.array([[10.0, 50.0], [40.0, 40.0], [70.0, 60.0]])
    draw_matches(image, image, kpts, kpts, np.arange(3), np.ones(3, bool), ["3 inliers"],
                 max_lines=2)
    draw_matches(image, image, kpts, kpts, np.arange(3), np.ones(3, bool), ["3 inliers"])
    draw_confidence(image, image, kpts, kpts, np.array([0.1, 0.5, 0.9]), [], max_lines=1)
    assert labels[0] == ["3 inliers", "2 of 3 lines drawn, evenly spread"]
    assert labels[1] == ["3 inliers"]
    assert labels[2][-1] == "1 of 3 lines drawn, evenly spread"


@pytest.mark.parametrize("shape", [(120, 330), (1600, 300), (96, 128), (300, 3570)])
def test_the_label_fits_the_picture(shape):
    """Sized from the height alone, it covered 40 % of a 160x120 pair and ran off a narrow
    warp picture ('image 0 w')."""
    import cv2
    from matching.viz import LABEL_MIN_SCALE, label_scale
    lines = ["gims: 1,234 keypoints / 1,100 keypoints", "1,076 inliers / 1,200 matches",
             "image 0 warped by H onto image 1"]
    scale = label_scale(shape, lines)
    width = max(cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] for t in lines)
    assert scale == LABEL_MIN_SCALE or (width <= shape[1] - 20
                                        and 10 + 30 * scale * len(lines) <= shape[0] / 3 + 1)
    assert label_scale((1800, 3000), lines) == 2.0               # large pictures: large text

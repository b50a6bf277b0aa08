"""Homography test-pair lists in the reference format, and loading one evaluation pair.

A pair list has one line per test image: `name h00 h01 h02 h10 h11 h12 h20 h21 h22`, the
row-major 3×3 homography in the *original* image's pixels (reference §5.1). Image 1 of the pair
is image 0 warped by that H. Blank lines and lines starting with '#' are ignored.

`generate_pair_list` replaces the reference's generate_pairs.py: it lists the folder in sorted
order (the reference used `os.listdir` order, so its image-to-H pairing depended on the file
system) and draws the image subset and the homographies from one seeded generator.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np

from common.atomic_files import save_text
from datasets.errors import DatasetError
from datasets.homographies import (TEST_PRESET, HomographyPreset, check_true_homography,
                                   sample_homography)
from datasets.images import list_images, read_image
from datasets.pairs import ImagePair, warp_and_resize

EVAL_SIZE = (800, 600)


@dataclass
class PairEntry:
    """One line of a pair list: image file name and H (3, 3) float64 in original pixels."""

    name: str
    H: np.ndarray


def format_pair_line(entry: PairEntry) -> str:
    """`name h00 … h22`; floats are written with repr so they read back exactly."""
    if not entry.name or any(c.isspace() for c in entry.name):
        raise ValueError(f"image names in pair lists cannot be empty or contain spaces: {entry.name!r}")
    values = np.asarray(entry.H, dtype=np.float64).reshape(9)
    return " ".join([entry.name] + [repr(float(v)) for v in values])


def parse_pair_line(line: str, where: str = "") -> PairEntry:
    """Inverse of format_pair_line; raises DatasetError naming `where` on malformed lines."""
    fields = line.split()
    if len(fields) != 10:
        raise DatasetError(f"{where}: expected 'name h00 ... h22' (10 fields), got {len(fields)}")
    try:
        H = np.array([float(v) for v in fields[1:]], dtype=np.float64).reshape(3, 3)
    except ValueError as err:
        raise DatasetError(f"{where}: bad number in pair line ({err})") from None
    return PairEntry(fields[0], check_true_homography(H, where))


def read_pair_list(path: str | Path) -> list[PairEntry]:
    """Read a pair list file. Raises DatasetError if it is missing or malformed."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"pair list not found: {path} (generate one with "
                           f"evaluation.pairlists.generate_pair_list)")
    try:
        text = path.read_text(encoding="utf-8-sig")  # a BOM is not a name
    except UnicodeDecodeError:
        raise DatasetError(f"{path} is not a text pair list ('name h00 ... h22' lines)") from None
    entries, lines = [], {}
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if line and not line.startswith("#"):
            entry = parse_pair_line(line, f"{path}:{number}")
            if entry.name in lines:      # results are keyed by the image name
                raise DatasetError(f"{path}:{number}: {entry.name} is listed twice (also on "
                                   f"line {lines[entry.name]})")
            lines[entry.name] = number
            entries.append(entry)
    if not entries:
        raise DatasetError(f"{path}: no pairs in it (only blank or # lines)")
    return entries


def write_pair_list(path: str | Path, entries: Iterable[PairEntry]) -> None:
    """Write entries, one `name h00 … h22` line each, whole or not at all."""
    save_text(path, "".join(format_pair_line(e) + "\n" for e in entries))


def generate_pair_list(image_dir: str | Path, count: int | None, seed: int,
                       preset: HomographyPreset = TEST_PRESET) -> list[PairEntry]:
    """Choose `count` images of a folder and a random homography for each, reproducibly.

    Args:
        image_dir: folder of images (listed in sorted order, unreadable files skipped).
        count: number of pairs; None takes every image.
        seed: the same seed (and folder contents) gives the same list.
        preset: homography ranges (TEST_PRESET: the reference's test-set generator).
    Returns:
        entries sorted by image name; each H is in that image's original pixels.
    """
    paths = list_images(image_dir).paths
    if count is not None and count > len(paths):
        raise DatasetError(f"asked for {count} pairs but {image_dir} has {len(paths)} readable images")
    rng = np.random.default_rng(seed)
    chosen = range(len(paths)) if count is None else np.sort(rng.choice(len(paths), count, replace=False))
    entries = []
    for i in chosen:
        h, w = read_image(paths[i]).shape[:2]
        entries.append(PairEntry(paths[i].name, sample_homography(w, h, preset, rng)))
    return entries


def load_eval_pair(image_path: str | Path, H: np.ndarray,
                   resize: tuple[int, int] | None = EVAL_SIZE, half_pixel: bool = True) -> ImagePair:
    """Build an evaluation pair like the reference's eval_homography.

    The image is read in colour, warped by H at its original resolution, then both images are
    resized to `resize` (W, H) with cv2.INTER_LINEAR (aspect ratio not kept) and H is rescaled
    (pixel-centre exact; `half_pixel=False` gives the reference's plain diagonal scaling).

    Returns:
        ImagePair(image0, image1, H) with H (3, 3) in the resized pixels.
    """
    return warp_and_resize(read_image(image_path), np.asarray(H, dtype=np.float64), resize,
                           interpolation=cv2.INTER_LINEAR, half_pixel=half_pixel)

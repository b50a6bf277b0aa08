"""Finding and reading the photographs that image pairs are made from.

`list_images(root)` accepts three layouts:

* a COCO root: `root/train2017/*.jpg` (the sub-folder is used when present);
* a flat folder of images (not recursive);
* a text file with one image path per line (relative paths are relative to the file's folder,
  blank lines and lines starting with '#' are ignored).

The listing is always sorted by path, never in `os.listdir` order, so the same folder gives the
same list on every file system. Files that OpenCV cannot decode (checked from the file header,
or fully with `verify=True`) are skipped and counted instead of crashing a long run.
"""
from __future__ import annotations

import filecmp
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import DatasetError

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".pbm", ".bmp", ".tif", ".tiff", ".webp")
COCO_SUBFOLDER = "train2017"


@dataclass
class ImageListing:
    """Readable image paths (sorted) and the files that were skipped as unreadable."""

    paths: list[Path]
    skipped: list[Path] = field(default_factory=list)

    @property
    def num_skipped(self) -> int:
        return len(self.skipped)

    def __len__(self) -> int:
        return len(self.paths)


def _is_image_name(path: Path) -> bool:
    return path.suffix.lower() in IMAGE_EXTENSIONS


def _candidates(root: Path) -> list[Path]:
    """Image-like paths under root (folder, COCO root or list file), sorted."""
    if root.is_file():
        base = root.parent
        try:
            text = root.read_text(encoding="utf-8-sig")  # a BOM is not a path
        except UnicodeDecodeError:       # an image or other binary file given as the source
            raise DatasetError(f"{root} is not a text file of image paths (expected a folder "
                               f"of images, a COCO root with {COCO_SUBFOLDER}/, or a text file "
                               "listing image paths, one per line)") from None
        lines = (ln.strip() for ln in text.splitlines())
        return [p if p.is_absolute() else base / p
                for p in (Path(ln) for ln in lines if ln and not ln.startswith("#"))]
    if (root / COCO_SUBFOLDER).is_dir():
        root = root / COCO_SUBFOLDER
    # Broken or looping links are listed too, so that they are counted as skipped.
    return sorted(p for p in root.iterdir()
                  if (p.is_file() or p.is_symlink()) and _is_image_name(p))


def is_readable(path: Path, verify: bool = False) -> bool:
    """True if OpenCV can read the file: header check, or a full decode with verify=True."""
    try:
        if not path.is_file() or path.stat().st_size == 0:
            return False
        if verify:
            return _decode(path, cv2.IMREAD_UNCHANGED) is not None
        return bool(cv2.haveImageReader(str(path)))
    except (OSError, cv2.error):
        return False


def list_images(root: str | Path, verify: bool = False) -> ImageListing:
    """List the readable images of a folder, COCO root or list file.

    Args:
        root: folder, COCO root (with train2017/) or text file of paths.
        verify: decode every file instead of checking its header (slow on big sets).
    Returns:
        ImageListing with sorted paths and the skipped (unreadable) files.
    Raises:
        DatasetError: root is missing, or holds no readable image.
    """
    root = Path(root)
    if not root.exists():
        raise DatasetError(f"image source not found: {root} (expected a folder of images, a COCO "
                           f"root with {COCO_SUBFOLDER}/, or a text file listing image paths)")
    listed = _candidates(root)
    paths, skipped = [], []
    for path in listed:
        (paths if is_readable(path, verify) else skipped).append(path)
    if not paths:
        raise DatasetError(f"no readable images in {root} ({len(listed)} candidate files, "
                           f"{len(skipped)} unreadable; extensions: {', '.join(IMAGE_EXTENSIONS)})")
    return ImageListing(paths=paths, skipped=skipped)


def unique_images(paths: list[Path]) -> tuple[list[Path], list[tuple[Path, Path]]]:
    """(``paths`` without repeats, in their order; [(left out, the kept path it repeats)]).

    A repeat is the same file named again (a list's repeated line, a symlink) or a
    byte-identical copy under another name: split as separate images, a copy of a held-out
    image would be trained on. Only files of equal size are compared, so a listing without
    copies costs one stat per file."""
    kept, repeats = [], []
    by_file, by_size = {}, {}
    for path in paths:
        real = os.path.realpath(path)
        size = os.path.getsize(real)
        twin = by_file.get(real) or next(
            (q for q in by_size.get(size, []) if filecmp.cmp(q, path, shallow=False)), None)
        if twin is not None:
            repeats.append((path, twin))
            continue
        by_file[real] = path
        by_size.setdefault(size, []).append(path)
        kept.append(path)
    return kept, repeats


def read_image(path: str | Path) -> np.ndarray:
    """Read an image as colour BGR (H, W, 3) uint8; grey files are expanded to 3 channels.

    Raises:
        DatasetError: the file is missing or cannot be decoded.
    """
    # Colour at the file's own depth, then to 8 bits as match.py reads it (matching.io): a
    # 12-bit PNG came out as 0..15 here (IMREAD_COLOR keeps the top 8 of 16 bits) and
    # stretched in match.py, so training and inference saw other pixels.
    image = _decode(Path(path), cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)
    if image is None:
        raise DatasetError(f"cannot read image {path}")
    if image.dtype == np.uint8:
        return image
    from matching.io import ImageError, to_bgr_uint8
    try:
        return to_bgr_uint8(image, str(path))
    except ImageError as exc:
        raise DatasetError(str(exc)) from None


def _decode(path: Path, flags: int) -> np.ndarray | None:
    """The file decoded as match.py decodes it (``matching.io.quiet_imdecode``): a truncated
    JPEG is None, without libjpeg's line on stderr (cv2.imread prints it and returns the part
    it read); None for a missing or empty file too."""
    from matching.io import quiet_imdecode
    if not path.is_file() or path.stat().st_size == 0:
        return None
    return quiet_imdecode(np.fromfile(str(path), dtype=np.uint8), flags)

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
            text = root.read_text()
        except UnicodeDecodeError:       # an image or other binary file given as the source
            raise DatasetError(f"{root} is not a text file of image paths (expected a folder "
                               f"of images, a COCO root with {COCO_SUBFOLDER}/, or a text file "
                               "listing image paths, one per line)") from None
        lines = (ln.strip() for ln in text.splitlines())
        return [p if p.is_absolute() else base / p
                for p in (Path(ln) for ln in lines if ln and not ln.startswith("#"))]
    if (root / COCO_SUBFOLDER).is_dir():
        root = root / COCO_SUBFOLDER
    return sorted(p for p in root.iterdir() if p.is_file() and _is_image_name(p))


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


def read_image(path: str | Path) -> np.ndarray:
    """Read an image as colour BGR (H, W, 3) uint8; grey files are expanded to 3 channels.

    Raises:
        DatasetError: the file is missing or cannot be decoded.
    """
    image = _decode(Path(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DatasetError(f"cannot read image {path}")
    return image


def _decode(path: Path, flags: int) -> np.ndarray | None:
    """The file decoded as match.py decodes it (``matching.io.quiet_imdecode``): a truncated
    JPEG is None, without libjpeg's line on stderr (cv2.imread prints it and returns the part
    it read); None for a missing or empty file too."""
    from matching.io import quiet_imdecode
    if not path.is_file() or path.stat().st_size == 0:
        return None
    return quiet_imdecode(np.fromfile(str(path), dtype=np.uint8), flags)

"""Oxford-Affine (VGG) image pairs with their true homographies, and OpenCV's graf sample pair.

Oxford-Affine layout (8 scenes × 6 images; image 1 is matched against images 2..6):

    <root>/<scene>/img1.ppm … img6.ppm     (boat ships .pgm; .png is accepted too)
    <root>/<scene>/H1to2p … H1to6p         (text 3×3, image-1 pixels → image-k pixels)

Some H files (leuven, for example) are not scaled to H[2, 2] = 1; they are normalised on load.
The reference never reads these H files (reference §5.2); here they give GT-correct match counts.

OpenCV's sample data has one pair of this set as graf1.png, graf3.png and H1to3p.xml (an OpenCV
FileStorage matrix). Debian's `opencv-doc` package installs them under
/usr/share/doc/opencv-doc/examples/data/ (not installed on every machine, hence the directory
argument).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from datasets.errors import DatasetError
from datasets.homographies import check_true_homography, normalise_homography

OXFORD_SCENES = ("bark", "bikes", "boat", "graf", "leuven", "trees", "ubc", "wall")
OXFORD_URL = "https://www.robots.ox.ac.uk/~vgg/research/affine/"
IMAGE_SUFFIXES = (".ppm", ".pgm", ".png")
OPENCV_SAMPLES_DIR = Path("/usr/share/doc/opencv-doc/examples/data")

_LAYOUT = (f"Download the sequences ({', '.join(OXFORD_SCENES)}) from {OXFORD_URL} and unpack "
           "them as <folder>/<scene>/img1.ppm ... img6.ppm (boat: .pgm) with the homography "
           "files <folder>/<scene>/H1to2p ... H1to6p (evaluate.py --set oxford-affine: <folder> "
           "is <data root>/oxford-affine).")


@dataclass
class OxfordPair:
    """One test pair: image 1 of `scene` against image k; H (3, 3) maps path0 pixels to path1."""

    scene: str
    k: int
    path0: Path
    path1: Path
    H: np.ndarray


def _missing(what: str) -> DatasetError:
    return DatasetError(f"Oxford-Affine: missing {what}. {_LAYOUT}")


def find_image(folder: Path, stem: str, suffixes: tuple[str, ...], missing) -> Path:
    """folder/stem with the first of the suffixes that exists; else raises missing(what)."""
    for suffix in suffixes:
        path = folder / f"{stem}{suffix}"
        if path.is_file():
            return path
    raise missing(f"{folder / stem}{{{','.join(suffixes)}}}")


def numbered_pairs(folder: Path, image, h_file, missing) -> list[OxfordPair]:
    """The 5 pairs (1, k), k = 2..6, of a folder of six numbered views (Oxford-Affine, HPatches).

    image(k) -> Path of view k; h_file(k) -> Path of the H from view 1 to view k; missing(what)
    -> the DatasetError to raise for an absent H file."""
    path0 = image(1)
    pairs = []
    for k in range(2, 7):
        h_path = h_file(k)
        if not h_path.is_file():
            raise missing(f"homography file {h_path}")
        pairs.append(OxfordPair(folder.name, k, path0, image(k), read_text_homography(h_path)))
    return pairs


def read_text_homography(path: Path) -> np.ndarray:
    """(3, 3) float64 from a whitespace-separated text file, normalised to H[2, 2] = 1."""
    try:
        H = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as err:
        raise DatasetError(f"cannot read homography {path}: {err}") from None
    if H.shape != (3, 3):
        raise DatasetError(f"homography {path} has shape {H.shape}, expected 3×3")
    return normalise_homography(check_true_homography(H, f"homography {path}"))


def scene_pairs(root: str | Path, scene: str) -> list[OxfordPair]:
    """The 5 pairs (img1, imgk), k = 2..6, of one scene."""
    scene_dir = Path(root) / scene
    if not scene_dir.is_dir():
        raise _missing(f"scene folder {scene_dir}")
    return numbered_pairs(scene_dir, lambda k: find_image(scene_dir, f"img{k}", IMAGE_SUFFIXES,
                                                          _missing),
                          lambda k: scene_dir / f"H1to{k}p", _missing)


def oxford_affine_pairs(root: str | Path,
                        scenes: tuple[str, ...] | list[str] = OXFORD_SCENES) -> list[OxfordPair]:
    """All pairs of the given scenes, in scene order then k = 2..6.

    Raises:
        DatasetError: naming the missing root, scene folder, image or H file, with the source
            URL and the expected layout.
    """
    root = Path(root)
    if not root.is_dir():
        raise _missing(f"data folder {root}")
    return [pair for scene in scenes for pair in scene_pairs(root, scene)]


def read_filestorage_matrix(path: Path) -> np.ndarray:
    """The first top-level matrix of an OpenCV FileStorage file (.xml, .yml, .xml.gz)."""
    try:    # OpenCV raises (cv2.error, then a SystemError) on a malformed or empty file
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError):
        storage = None
    try:
        matrix = storage.getFirstTopLevelNode().mat() if storage and storage.isOpened() else None
    finally:
        if storage is not None:
            storage.release()
    if matrix is None or matrix.shape != (3, 3):
        raise DatasetError(f"{path} does not hold a 3×3 OpenCV matrix")
    return check_true_homography(matrix, str(path))


def opencv_graf_pair(directory: str | Path = OPENCV_SAMPLES_DIR) -> OxfordPair:
    """OpenCV's sample pair graf1.png → graf3.png with H1to3p.xml (or .xml.gz).

    Raises:
        DatasetError: a file is missing; the message says where the files come from.
    """
    directory = Path(directory)
    files = [directory / "graf1.png", directory / "graf3.png"]
    xml = next((p for p in (directory / "H1to3p.xml", directory / "H1to3p.xml.gz") if p.is_file()),
               directory / "H1to3p.xml")
    missing = [str(p) for p in files + [xml] if not p.is_file()]
    if missing:
        raise DatasetError(f"OpenCV sample pair: missing {', '.join(missing)}. The files are in "
                           f"OpenCV's samples/data folder; Debian's opencv-doc package installs "
                           f"them under {OPENCV_SAMPLES_DIR}.")
    return OxfordPair("graf", 3, files[0], files[1], normalise_homography(read_filestorage_matrix(xml)))

"""HPatches sequences (Balntas et al., CVPR 2017): the homography benchmark of SuperGlue's and
LightGlue's users, read from its release folder.

Layout (the `hpatches-sequences-release.tar.gz` archive, unpacked):

    <root>/hpatches-sequences-release/<sequence>/1.ppm … 6.ppm, H_1_2 … H_1_6

57 illumination sequences (`i_*`: one viewpoint, light changes) and 59 viewpoint sequences
(`v_*`: planar scenes seen from six places). Image 1 of each sequence is matched against images
2..6; `H_1_k` (text 3×3) maps image-1 pixels to image-k pixels.

The pairs follow glue-factory's HPatches protocol (`../shared/docs/peers.md` §2.3): the 8
sequences with oversized images are left out, so 108 sequences give 540 pairs, and each image
is resized so that its short side is 480 px with the true H re-expressed in the resized pixels.
"""
from __future__ import annotations

from pathlib import Path

from datasets.errors import DatasetError
from evaluation.oxford import OxfordPair, find_image, numbered_pairs

HPATCHES_FOLDERS = ("hpatches-sequences-release", "hpatches")
HPATCHES_URL = "https://github.com/hpatches/hpatches-dataset"
# Left out by glue-factory's protocol: their images are much larger than the others'.
HPATCHES_SKIPPED = ("i_contruction", "i_crownnight", "i_dc", "i_pencils", "i_whitebuilding",
                    "v_artisans", "v_astronautis", "v_talent")
HPATCHES_SEQUENCES = 116      # in the release: 57 illumination, 59 viewpoint
HPATCHES_SHORT_SIDE = 480
IMAGE_SUFFIXES = (".ppm", ".png", ".jpg")

LAYOUT = (f"Download hpatches-sequences-release.tar.gz ({HPATCHES_URL}) and unpack it as "
          "<root>/hpatches-sequences-release/<sequence>/1.ppm ... 6.ppm with H_1_2 ... H_1_6; "
          "set <root> with --data_root")


def hpatches_folder(root: Path) -> Path:
    """The folder that holds the sequences: one of HPATCHES_FOLDERS under root, or root itself."""
    for candidate in [root / f for f in HPATCHES_FOLDERS] + [root]:
        if candidate.is_dir() and any(_is_sequence(d) for d in candidate.iterdir()):
            return candidate
    raise DatasetError(f"hpatches: no i_*/v_* sequence folder under {root}. {LAYOUT}")


def _is_sequence(path: Path) -> bool:
    return path.is_dir() and path.name[:2] in ("i_", "v_")


def _missing(what: str) -> DatasetError:
    return DatasetError(f"hpatches: missing {what}. {LAYOUT}")


def sequence_pairs(sequence: Path) -> list[OxfordPair]:
    """The 5 pairs (1, k), k = 2..6, of one sequence; H (3, 3) in the images' own pixels."""
    return numbered_pairs(sequence, lambda k: find_image(sequence, str(k), IMAGE_SUFFIXES,
                                                         _missing),
                          lambda k: sequence / f"H_1_{k}", _missing)


def hpatches_pairs(root: str | Path, skip: tuple[str, ...] = HPATCHES_SKIPPED
                   ) -> tuple[list[OxfordPair], list[str]]:
    """(pairs in sequence order then k, the names of the sequences left out that were present).

    Raises:
        DatasetError: no sequence folder, or a sequence without an image or an H file.
    """
    folder = hpatches_folder(Path(root))
    sequences = sorted(d for d in folder.iterdir() if _is_sequence(d))
    kept = [s for s in sequences if s.name not in skip]
    if not kept:
        raise DatasetError(f"hpatches: every sequence in {folder} is one the protocol leaves out")
    left_out = [s.name for s in sequences if s.name in skip]
    return [pair for s in kept for pair in sequence_pairs(s)], left_out

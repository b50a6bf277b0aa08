"""The evaluation sets, as lists of pairs with a true homography each.

Data layout under the data root (``--data_root`` or ``$GIMS_DATA_ROOT``); the reference's asset
names (second column) are accepted too:

    <root>/coco_test/*.jpg               coco_test_images/      COCO 2017 test images
    <root>/coco_test_homo.txt            coco_test_images_homo.txt      (optional pair list)
    <root>/rgbd_indoor/*.png             indoor_test_images/    DIML RGB-D indoor test images
    <root>/rgbd_indoor_homo.txt          indoor_test_images_homo.txt
    <root>/rgbd_outdoor/*.png            outdoor_test_images/   DIML RGB-D outdoor test images
    <root>/rgbd_outdoor_homo.txt         outdoor_test_images_homo.txt
    <root>/oxford-affine/<scene>/img1.ppm … img6.ppm, H1to2p … H1to6p      (oxford_affine/)
    <root>/graf/graf1.png graf3.png H1to3p.xml    (or <root> itself, or Debian's opencv-doc dir)
    <root>/hpatches-sequences-release/<seq>/1.ppm … 6.ppm, H_1_2 … H_1_6     (evaluation/hpatches.py)

A pair list has `name h00 … h22` lines (evaluation/pairlists.py). When a set has none (and no
``--pairs``), one is drawn reproducibly from the sorted image folder with the seed and the TEST
homography preset and written to the output folder, so the run can be repeated exactly.

Synthetic-pair sets (samples, coco-test, rgbd-*): image 0 and its warp by H, both resized to
800×600 with H rescaled (`load_eval_pair`). Oxford-Affine and graf pairs are two real photographs
at their own resolution with the dataset's H; HPatches pairs are resized to a short side of
480 px (glue-factory's protocol), H with them.

`samples` needs no data: scikit-image's shipped photographs, each warped by a seeded
TEST-preset homography.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from datasets.errors import DatasetError
from datasets.homographies import TEST_PRESET, sample_homography
from datasets.images import list_images, read_image
from datasets.pairs import ImagePair, resize_short_side, warp_and_resize
from evaluation.hpatches import (HPATCHES_SEQUENCES, HPATCHES_SHORT_SIDE, HPATCHES_SKIPPED,
                                hpatches_pairs)
from evaluation.oxford import (OPENCV_SAMPLES_DIR, OXFORD_SCENES, OXFORD_URL, opencv_graf_pair,
                               scene_pairs)
from evaluation.pairlists import (EVAL_SIZE, PairEntry, generate_pair_list, load_eval_pair,
                                  read_pair_list, write_pair_list)
from matching.io import MIN_SIDE

SET_NAMES = ("samples", "coco-test", "rgbd-indoor", "rgbd-outdoor", "oxford-affine", "graf",
             "hpatches", "heldout", "val")
DATA_ROOT_ENV = "GIMS_DATA_ROOT"


@dataclass(frozen=True)
class ListLayout:
    """Where a synthetic-pair set lives under the data root, and where it comes from."""

    folders: tuple[str, ...]
    lists: tuple[str, ...]
    source: str
    default_count: int      # pairs drawn when no list exists (the paper's count)


LIST_SETS = {
    "coco-test": ListLayout(("coco_test", "coco_test_images"),
                            ("coco_test_homo.txt", "coco_test_images_homo.txt"),
                            "the COCO 2017 test images (test2017.zip) from https://cocodataset.org",
                            1000),
    "rgbd-indoor": ListLayout(("rgbd_indoor", "indoor_test_images"),
                              ("rgbd_indoor_homo.txt", "indoor_test_images_homo.txt"),
                              "the DIML RGB-D indoor test images from https://dimlrgbd.github.io",
                              503),
    "rgbd-outdoor": ListLayout(("rgbd_outdoor", "outdoor_test_images"),
                               ("rgbd_outdoor_homo.txt", "outdoor_test_images_homo.txt"),
                               "the DIML RGB-D outdoor test images from https://dimlrgbd.github.io",
                               500),
}
OXFORD_FOLDERS = ("oxford-affine", "oxford_affine")
GRAF_FILES = ("graf1.png", "graf3.png")

# scikit-image's shipped photographs of real scenes (no drawings, scans or microscopy).
SAMPLE_IMAGES = ("astronaut", "brick", "camera", "chelsea", "coffee", "coins", "moon",
                 "motorcycle", "rocket")


@dataclass(frozen=True)
class PairSpec:
    """One evaluation pair, cheap to pickle; ``load()`` builds the images.

    source: "list" (path0 warped by H, original px), "sample" (a scikit-image photograph warped
    by H), or "real" (path0 -> path1, H in their pixels; resized to ``short_side`` when set).
    """

    name: str
    source: str
    H: tuple[float, ...]                   # 9 values, row-major
    path0: str = ""
    path1: str = ""
    sample: str = ""
    eval_size: tuple[int, int] | None = EVAL_SIZE
    scene: str = ""
    k: int = 0
    short_side: int | None = None          # "real": resize each image to this short side

    @property
    def H_matrix(self) -> np.ndarray:
        return np.asarray(self.H, dtype=np.float64).reshape(3, 3)

    def load(self) -> ImagePair:
        """(image0, image1, H) in the pixels the methods see (BGR uint8, H image0 -> image1)."""
        if self.source == "list":
            return load_eval_pair(self.path0, self.H_matrix, self.eval_size)
        if self.source == "sample":
            return warp_and_resize(sample_image(self.sample), self.H_matrix, self.eval_size,
                                   interpolation=cv2.INTER_LINEAR)
        if self.source == "real":
            pair = ImagePair(read_image(self.path0), read_image(self.path1), self.H_matrix)
            return pair if self.short_side is None else resize_short_side(pair, self.short_side)
        raise ValueError(f"unknown pair source {self.source!r}")

    @property
    def file_stem(self) -> str:
        """The name made safe for file names."""
        return re.sub(r"[^A-Za-z0-9._-]+", "_", self.name)


@dataclass
class EvalSet:
    """A named list of pairs, with what the run should say about them."""

    name: str
    pairs: list[PairSpec]
    description: str
    notes: list[str] = field(default_factory=list)
    # (label, scene prefix): subsets the AUC table is also given for, e.g. HPatches' i_ / v_
    scene_groups: tuple[tuple[str, str], ...] = ()


def sample_image(name: str) -> np.ndarray:
    """A scikit-image sample photograph as BGR uint8 (grey ones expanded to 3 channels)."""
    from skimage import data
    image = data.stereo_motorcycle()[0] if name == "motorcycle" else getattr(data, name)()
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    return cv2.cvtColor(image[..., :3], cv2.COLOR_RGB2BGR)


def _h_tuple(H: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(H, dtype=np.float64).reshape(9))


def samples_set(seed: int, eval_size=EVAL_SIZE, output_dir: Path | None = None) -> EvalSet:
    """scikit-image photographs, each with a TEST-preset homography drawn from one seeded rng."""
    rng = np.random.default_rng(seed)
    pairs, entries = [], []
    for name in SAMPLE_IMAGES:
        h, w = sample_image(name).shape[:2]
        H = sample_homography(w, h, TEST_PRESET, rng)
        pairs.append(PairSpec(name, "sample", _h_tuple(H), sample=name, eval_size=eval_size))
        entries.append(PairEntry(name, H))
    notes = _save_drawn_list(output_dir, f"pairs_samples_seed{seed}.txt", entries)
    return EvalSet("samples", pairs, f"{len(pairs)} scikit-image photographs warped by "
                   f"TEST-preset homographies (seed {seed}), {_size(eval_size)}", notes)


def _save_drawn_list(output_dir: Path | None, name: str, entries: list) -> list[str]:
    """Write a drawn pair list into the output folder (so the run can be repeated exactly)."""
    if output_dir is None:
        return []
    path = Path(output_dir) / name
    path.parent.mkdir(parents=True, exist_ok=True)
    write_pair_list(path, entries)
    return [f"pair list written to {path}"]


def _size(eval_size) -> str:
    return "native resolution" if eval_size is None else f"{eval_size[0]}×{eval_size[1]}"


def _layout_hint(name: str) -> str:
    lay = LIST_SETS[name]
    return (f"Get {lay.source} and lay them out as <root>/{lay.folders[0]}/*.jpg|png, optionally "
            f"with a pair list <root>/{lay.lists[0]} ('name h00 ... h22' lines; drawn from --seed "
            f"when missing); set <root> with --data_root or ${DATA_ROOT_ENV}.")


def _require_root(name: str, data_root: Path | None, hint: str) -> Path:
    if data_root is None:
        raise DatasetError(f"{name}: no data root given (--data_root or ${DATA_ROOT_ENV}). {hint}")
    if not data_root.is_dir():
        raise DatasetError(f"{name}: data root {data_root} is not a folder. {hint}")
    return data_root


def list_set(name: str, data_root: Path | None, seed: int, pairs_file: Path | None = None,
             count: int | None = None, eval_size=EVAL_SIZE,
             output_dir: Path | None = None) -> EvalSet:
    """coco-test / rgbd-indoor / rgbd-outdoor: a folder of photographs plus a pair list."""
    lay = LIST_SETS[name]
    root = _require_root(name, data_root, _layout_hint(name))
    folder = next((root / f for f in lay.folders if (root / f).is_dir()), None)
    if folder is None:
        looked = ", ".join(f"{f}/" for f in lay.folders)
        raise DatasetError(f"{name}: image folder not found in {root} (looked for {looked}). "
                           f"{_layout_hint(name)}")
    notes = []
    list_path = pairs_file or next((root / f for f in lay.lists if (root / f).is_file()), None)
    if list_path is not None:
        if count is not None:   # it was ignored: the list ran whole
            raise DatasetError(f"{name}: --num_pairs draws a pair list, and {list_path} is one; "
                               f"it is used whole (--limit N evaluates its first N)")
        entries = read_pair_list(list_path)
        notes.append(f"pair list {list_path}")
    else:
        listing = list_images(folder)
        wanted = count or lay.default_count
        n = min(wanted, len(listing.paths))
        entries = generate_pair_list(folder, n, seed)
        notes.append(f"no pair list: drew {n} pairs from {folder} (seed {seed}, TEST preset)")
        if n < wanted:    # beside the paper's 1,000-pair figures, a short set must say so
            notes.append(f"{wanted} pairs asked for, and {folder} holds {len(listing.paths)} "
                         f"readable images: {n} pairs")
        if listing.skipped:
            shown = ", ".join(p.name for p in listing.skipped[:3])
            more = f" and {len(listing.skipped) - 3} more" if len(listing.skipped) > 3 else ""
            notes.append(f"{len(listing.skipped)} unreadable files left out: {shown}{more}")
        if output_dir is not None:
            out = Path(output_dir) / f"pairs_{name}_seed{seed}.txt"
            out.parent.mkdir(parents=True, exist_ok=True)
            write_pair_list(out, entries)
            notes.append(f"pair list written to {out}")
    outside = [e.name for e in entries if Path(e.name).is_absolute() or ".." in Path(e.name).parts]
    if outside:     # folder / "/abs/x.jpg" is /abs/x.jpg: an image from outside the set
        raise DatasetError(f"{name}: pair list names must be file names in {folder}, got "
                           f"{outside[0]!r}")
    missing = [e.name for e in entries if not (folder / e.name).is_file()]
    if missing:
        raise DatasetError(f"{name}: {len(missing)} images of the pair list are not in {folder} "
                           f"(first: {missing[0]}). {_layout_hint(name)}")
    pairs = [PairSpec(e.name, "list", _h_tuple(e.H), path0=str(folder / e.name),
                      eval_size=eval_size) for e in entries]
    return EvalSet(name, pairs, f"{len(pairs)} images of {folder} and their warps, "
                   f"{_size(eval_size)}", notes)


def _real_spec(p, short_side: int | None = None) -> PairSpec:
    return PairSpec(f"{p.scene}-1to{p.k}", "real", _h_tuple(p.H), path0=str(p.path0),
                    path1=str(p.path1), eval_size=None, scene=p.scene, k=p.k,
                    short_side=short_side)


def oxford_set(data_root: Path | None) -> EvalSet:
    """Oxford-Affine: image 1 of each scene against images 2..6, with the dataset's H files."""
    hint = (f"Download the 8 sequences ({', '.join(OXFORD_SCENES)}) from {OXFORD_URL} and unpack "
            f"them as <root>/oxford-affine/<scene>/img1.ppm ... img6.ppm with H1to2p ... H1to6p; "
            f"set <root> with --data_root or ${DATA_ROOT_ENV}.")
    root = _require_root("oxford-affine", data_root, hint)
    folder = next((root / f for f in OXFORD_FOLDERS if (root / f).is_dir()), None)
    if folder is None:
        raise DatasetError(f"oxford-affine: folder {root / OXFORD_FOLDERS[0]} not found. {hint}")
    scenes = [s for s in OXFORD_SCENES if (folder / s).is_dir()]
    if not scenes:
        raise DatasetError(f"oxford-affine: no scene folder in {folder}. {hint}")
    pairs = [_real_spec(p) for scene in scenes for p in scene_pairs(folder, scene)]
    absent = [s for s in OXFORD_SCENES if s not in scenes]
    notes = [f"scenes missing from {folder}: {', '.join(absent)}"] if absent else []
    return EvalSet("oxford-affine", pairs, f"Oxford-Affine, {len(scenes)} scenes × 5 pairs "
                   f"(img1 vs img2..6), native resolution, dataset homographies", notes)


def graf_set(data_root: Path | None) -> EvalSet:
    """OpenCV's sample pair graf1 -> graf3 with H1to3p.xml."""
    dirs = ([data_root, data_root / "graf"] if data_root else []) + [OPENCV_SAMPLES_DIR]
    folder = next((d for d in dirs if all((d / f).is_file() for f in GRAF_FILES)), None)
    if folder is None:
        looked = ", ".join(str(d) for d in dirs)
        raise DatasetError(f"graf: graf1.png / graf3.png / H1to3p.xml not found (looked in "
                           f"{looked}). They are OpenCV's sample data (samples/data in the OpenCV "
                           f"sources; Debian's opencv-doc package installs them under "
                           f"{OPENCV_SAMPLES_DIR}); put them in <root>/graf/ or pass that folder "
                           f"as --data_root.")
    return EvalSet("graf", [_real_spec(opencv_graf_pair(folder))],
                   f"OpenCV sample pair graf1 -> graf3 from {folder}, native resolution")


def hpatches_set(data_root: Path | None) -> EvalSet:
    """HPatches sequences: image 1 of each against images 2..6, 540 pairs when complete."""
    from evaluation.hpatches import LAYOUT
    root = _require_root("hpatches", data_root, LAYOUT + f" or ${DATA_ROOT_ENV}.")
    found, left_out = hpatches_pairs(root)
    pairs = [_real_spec(p, HPATCHES_SHORT_SIDE) for p in found]
    sequences = list(dict.fromkeys(p.scene for p in pairs))
    views = sum(s.startswith("v_") for s in sequences)
    notes = [f"left out, as glue-factory does (oversized images): {', '.join(left_out)}"
             ] if left_out else []
    protocol = HPATCHES_SEQUENCES - len(HPATCHES_SKIPPED)
    if len(sequences) < protocol:    # a partial download, set beside 540-pair figures
        notes.append(f"{len(sequences)} of the protocol's {protocol} sequences found: the "
                     f"release is incomplete")
    return EvalSet("hpatches", pairs, f"HPatches, {len(sequences)} sequences ({views} viewpoint, "
                   f"{len(sequences) - views} illumination) × 5 pairs (1 vs 2..6), each image "
                   f"resized to a short side of {HPATCHES_SHORT_SIDE} px, dataset homographies, "
                   f"without the {len(HPATCHES_SKIPPED)} oversized sequences glue-factory leaves "
                   f"out", notes, scene_groups=(("illumination", "i_"), ("viewpoint", "v_")))


def heldout_set(data_root: Path | None, seed: int, count: int | None = None,
                eval_size=EVAL_SIZE, output_dir: Path | None = None, part: str = "heldout",
                heldout: int = 200, val: int = 50, split_seed: int = 0,
                pairs_file: Path | None = None) -> EvalSet:
    """The images train.py's default split keeps out of training (200 of --data_root, split
    seed 0), each warped by a seeded TEST-preset homography: pairs the networks never saw.

    part='val' gives the split's 50 validation images instead (what training validates on and
    what evaluation settings are chosen on, so that the held-out pairs stay unseen).
    ``pairs_file`` (a `name h00 ... h22` list) gives the pairs instead of the seeded draw; every
    image it names must be one of the part's, so that a list cannot bring training images in."""
    from datasets.split import split_images
    if data_root is None or not Path(data_root).exists():   # a folder, COCO root or list file
        given = "" if data_root is None else f"--data_root {data_root} does not exist; "
        raise DatasetError(f"{part}: {given}give --data_root as the images the weights were "
                           "trained from (e.g. ../shared/data/train-photos; a folder, COCO root "
                           "or list file, as train.py --data); they are train.py's default split "
                           "(200 held out, 50 validation, split seed 0)")
    if part not in ("heldout", "val"):
        raise ValueError(f"part must be 'heldout' or 'val', got {part!r}")
    held = split_images(list_images(data_root).paths, heldout=heldout, val=val,
                        seed=split_seed)[part]
    kind = "held-out" if part == "heldout" else "validation"
    if pairs_file is not None:
        return _listed_split_set(part, kind, held, pairs_file, count, eval_size)
    held = sorted(held)[: count or len(held)]
    rng = np.random.default_rng(seed)
    pairs, entries = [], []
    for path in held:
        h, w = read_image(path).shape[:2]
        H = sample_homography(w, h, TEST_PRESET, rng)
        entries.append(PairEntry(path.name, H))
        pairs.append(PairSpec(path.name, "list", _h_tuple(H), path0=str(path), eval_size=eval_size))
    notes = [f"{len(pairs)} {kind} images of {data_root} (train.py split seed 0), seed {seed}"]
    notes += _save_drawn_list(output_dir, f"pairs_{part}_seed{seed}.txt", entries)
    return EvalSet(part, pairs, f"{len(pairs)} {kind} photographs and their warps, "
                   f"{_size(eval_size)}", notes)


def _listed_split_set(part: str, kind: str, images: list, pairs_file: Path,
                      count: int | None, eval_size) -> EvalSet:
    """heldout / val pairs from a pair list whose images must all belong to the part."""
    by_name = {path.name: path for path in images}
    entries = read_pair_list(pairs_file)[: count or None]
    pairs = []
    for entry in entries:
        if entry.name not in by_name:
            raise DatasetError(f"{pairs_file}: {entry.name} is not one of the {len(images)} "
                               f"{kind} images of train.py's split (--set {part})")
        pairs.append(PairSpec(entry.name, "list", _h_tuple(entry.H),
                              path0=str(by_name[entry.name]), eval_size=eval_size))
    return EvalSet(part, pairs, f"{len(pairs)} {kind} photographs and their warps from "
                   f"{pairs_file}, {_size(eval_size)}", [f"pair list {pairs_file}"])


def _check_real_images(eval_set: EvalSet) -> EvalSet:
    """A dataset's own pairs: every image file must decode, checked before any method runs
    (one line for the first bad file, not one error per pair and method). A full decode, as a
    cut-off file can have a valid header: about 1.2 s for HPatches' 696 images here."""
    for path in dict.fromkeys(p for pair in eval_set.pairs for p in (pair.path0, pair.path1)):
        if not path:
            continue
        try:
            h, w = read_image(path).shape[:2]
        except DatasetError:
            raise DatasetError(f"{eval_set.name}: cannot read image {path} (missing, empty, "
                               "cut off or not an image); fix or replace the file") from None
        if min(h, w) < MIN_SIDE:
            raise DatasetError(f"{eval_set.name}: image {path} is {w}x{h} px; every method "
                               f"needs at least {MIN_SIDE} px per side")
    return eval_set


def resolve_set(name: str, data_root: str | Path | None = None, seed: int = 0,
                pairs_file: str | Path | None = None, count: int | None = None,
                eval_size=EVAL_SIZE, output_dir: str | Path | None = None) -> EvalSet:
    """Build the named set; raises DatasetError (one line: what is missing, where to get it)."""
    data_root = Path(data_root) if data_root else None
    pairs_file = Path(pairs_file) if pairs_file else None
    output_dir = Path(output_dir) if output_dir else None
    if pairs_file is not None and not pairs_file.is_file():
        raise DatasetError(f"pair list {pairs_file} not found")
    if name == "samples":
        if pairs_file is not None:
            entries = read_pair_list(pairs_file)
            unknown = [e.name for e in entries if e.name not in SAMPLE_IMAGES]
            if unknown:
                raise DatasetError(f"samples: unknown sample {unknown[0]!r} in {pairs_file} "
                                   f"(known: {', '.join(SAMPLE_IMAGES)})")
            pairs = [PairSpec(e.name, "sample", _h_tuple(e.H), sample=e.name, eval_size=eval_size)
                     for e in entries]
            return EvalSet(name, pairs, f"{len(pairs)} scikit-image photographs from {pairs_file}",
                           [f"pair list {pairs_file}"])
        return samples_set(seed, eval_size, output_dir)
    if name in LIST_SETS:
        return list_set(name, data_root, seed, pairs_file, count, eval_size, output_dir)
    if pairs_file is not None and name in ("oxford-affine", "graf", "hpatches"):
        raise DatasetError(f"--pairs does not apply to --set {name}: its pairs and homographies "
                           f"are the dataset's own")
    if name in ("oxford-affine", "graf", "hpatches"):
        build = {"oxford-affine": oxford_set, "graf": graf_set, "hpatches": hpatches_set}[name]
        return _check_real_images(build(data_root))
    if name in ("heldout", "val"):
        return heldout_set(data_root, seed, count, eval_size, output_dir, part=name,
                           pairs_file=pairs_file)
    raise ValueError(f"unknown set {name!r}; choose one of {', '.join(SET_NAMES)}")

"""Precomputed training pairs: the frozen front end run once, so a 2-core CPU can train.

SIFT, the pyramid and patch cutting are frozen during training (and CAR-HyNet too when the
matcher trains), yet they cost more than a training step. ``build_cache`` makes one homography
pair per image (``HomographyPairDataset``: seeded per (seed, epoch, index)), detects SIFT on both
views, cuts every keypoint's 32x32 colour patch and computes the ground truth, and stores it all
in one ``.npz`` per pair:

    kpts0 (N,2) float32, kpts1 (M,2), patches0 (N,3,32,32) uint8, patches1 (M,3,32,32) uint8,
    gt0 (N,) int64, gt1 (M,), H (3,3) float64, size (2,) = (W, H),
    sift0 (N,128) float16, sift1 (M,128): OpenCV's SIFT descriptors of the same keypoints (the
    baseline CAR-HyNet's validation reports beside its own figure)

``sources.json`` beside the pairs holds each image's sha1, so that a pair whose image was
overwritten in place is made again (``drop_stale_pairs``).

``add_descriptors`` later appends CAR-HyNet descriptors desc0 (N,128) / desc1 (M,128) float16
computed by a given network, for the matcher's training, with the stamp that says which:
desc_carhynet (the network file's ``carhynet_fingerprint``) and desc_keypoints (K: only the
strongest K keypoints per side are described; 0 = all). ``describe_record`` does the same for a
pair in memory, which is how ``datasets.grow_pair_cache`` writes complete pairs one at a time.
"""
from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import zipfile
from pathlib import Path

import numpy as np

from datasets.errors import DatasetError

CACHE_VERSION = 2     # 2: SIFT descriptors stored


def pair_record(dataset, index: int, max_keypoints: int) -> dict:
    """One cached pair (the module doc's fields, without descriptors) of ``dataset[index]``."""
    from datasets.ground_truth import gt_matches
    from features.patches import extract_patches
    from features.sift import detect_sift, sift_descriptors

    item = dataset[index]
    out = {"H": item["H_0to1"].numpy()}
    size = dataset.size
    kpts = []
    for k in ("0", "1"):
        image = item[f"image{k}"].numpy()
        kp = detect_sift(image, max_keypoints)
        patches = extract_patches(image, kp)
        out[f"kpts{k}"] = kp.xy.astype(np.float32)
        out[f"patches{k}"] = np.round(patches * 255).astype(np.uint8)
        out[f"sift{k}"] = sift_descriptors(image, kp).astype(np.float16)
        kpts.append(kp.xy)
    out["gt0"], out["gt1"] = gt_matches(kpts[0], kpts[1], out["H"], size, size)
    out["size"] = np.array(size, np.int32)
    return out


def _worker(args):
    paths, indices, folder, seed, size, max_keypoints, photometric = args
    import cv2
    cv2.setNumThreads(1)
    from datasets.homographies import TRAIN_PRESET
    from datasets.pairs import HomographyPairDataset
    ds = HomographyPairDataset(paths, TRAIN_PRESET, size, photometric=photometric, seed=seed)
    done = 0
    for i in indices:
        target = Path(folder) / f"{i:06d}.npz"
        if target.exists() and readable_record(target):
            continue     # a truncated one (a full disk, a killed copy) is made again
        save_record(pair_record(ds, i, max_keypoints), target)
        done += 1
    return done


def cache_key(paths: list[Path], seed: int, size, max_keypoints: int, photometric: bool) -> str:
    """Settings and image list fingerprint; a changed setting means a new cache folder."""
    blob = json.dumps({"v": CACHE_VERSION, "paths": [str(p) for p in paths], "seed": seed,
                       "size": list(size), "k": max_keypoints, "photo": photometric})
    return hashlib.sha1(blob.encode()).hexdigest()[:12]


def write_settings(target: Path, paths: list[Path], seed: int, size, max_keypoints: int,
                   photometric: bool) -> None:
    """Create a cache folder and record what its pairs were made from (left as it is when it
    says so already: a complete cache on a read-only disk was refused, Errno 13)."""
    text = json.dumps({"seed": seed, "size": list(size), "max_keypoints": max_keypoints,
                       "photometric": photometric, "images": [str(p) for p in paths]}, indent=1)
    settings = target / "settings.json"
    if not (settings.is_file() and settings.read_text() == text):
        from common.atomic_files import save_text
        save_text(settings, text)      # makes the folder; a reader never sees half of it
    drop_stale_pairs(target, paths)


def _image_sha1(path) -> str | None:
    """The image file's sha1; None when it cannot be read (its pair reports that when made)."""
    from common.fingerprints import file_sha1
    try:
        return file_sha1(path)
    except OSError:
        return None


def _recorded_sources(target: Path):
    """The image digests ``sources.json`` recorded, or None (none recorded, or unreadable)."""
    try:
        return json.loads((target / "sources.json").read_text())
    except (OSError, ValueError):
        return None


def stale_pairs(target: Path, paths: list[Path]) -> tuple[list[int], list, list | None]:
    """(indices of the pairs present whose image's sha1 is not the recorded one, the digests
    now, the digests recorded or None). Nothing is stale in a folder without a record
    (nothing to compare with)."""
    now = [_image_sha1(p) for p in paths]
    before = _recorded_sources(target)
    if not (isinstance(before, list) and len(before) == len(now)):
        return [], now, before
    return [i for i, (old, new) in enumerate(zip(before, now))
            if old != new and (target / f"{i:06d}.npz").exists()], now, before


def drop_stale_pairs(target: Path, paths: list[Path]) -> int:
    """Delete the pairs whose image changed since they were made; returns how many.

    The folder's key holds the image paths, not their contents, so an image overwritten in
    place would otherwise go on training and validating as it was. ``sources.json`` records
    each image's sha1 (index i's pair is ``i:06d.npz``); a pair whose image now has another
    digest is removed, and the builder makes it again. A folder from before the record
    existed gets one from the images as they are now."""
    stale, now, before = stale_pairs(target, paths)
    for index in stale:
        (target / f"{index:06d}.npz").unlink()
    if stale:
        print(f"note: {len(stale)} image(s) of {target} changed since their pairs were made; "
              f"those pairs are made again")
    if before != now:
        from common.atomic_files import save_text
        try:
            save_text(target / "sources.json", json.dumps(now))
        except PermissionError:        # a finished cache on a read-only disk still trains
            print(f"note: {target} is read-only, so its images' digests are not recorded: "
                  f"an image changed later would not be noticed there")
    return len(stale)


def build_cache(paths: list[Path], folder: str | Path, seed: int = 0, size=(640, 480),
                max_keypoints: int = 1024, photometric: bool = True, workers: int = 2) -> Path:
    """Fill ``folder/<key>/`` with one npz per image; resumable (existing pairs are kept)."""
    if not paths:
        raise DatasetError("no training images to cache")
    target = Path(folder) / cache_key(paths, seed, size, max_keypoints, photometric)
    write_settings(target, paths, seed, size, max_keypoints, photometric)
    chunks = [list(range(w, len(paths), workers)) for w in range(workers)]
    jobs = [(paths, c, str(target), seed, tuple(size), max_keypoints, photometric) for c in chunks]
    if workers <= 1:
        _worker(jobs[0])
    else:
        from matching.cli import one_line_warnings   # a skipped image: one line, not two
        from common.interrupt import signals_ignored  # Ctrl-C stops the pool, not each worker
        with signals_ignored():
            pool = mp.get_context("spawn").Pool(workers, initializer=one_line_warnings)
        with pool:
            pool.map(_worker, jobs)
    return target


def cached_pairs(folder: str | Path) -> list[Path]:
    # Hidden names are writers' temporaries (atomic_write); '.tmp.npz' the older writers' ones.
    files = sorted(p for p in Path(folder).glob("*.npz")
                   if not p.name.startswith(".") and not p.name.endswith(".tmp.npz"))
    if not files:
        raise DatasetError(f"no cached pairs in {folder}")
    return files


def carhynet_fingerprint(weights_dir) -> str:
    """First 12 hex digits of the sha1 of ``weights_dir/car_hynet.pt``: which network described
    a cached pair. WeightsNotFoundError (one line) when the folder holds no such file."""
    from models.weights import CARHYNET_FILE, WeightsNotFoundError, carhynet_sha1, weights_folder
    folder = weights_folder(weights_dir, "--carhynet_weights")
    sha1 = carhynet_sha1(folder)
    if sha1 is None:
        raise WeightsNotFoundError(f"{folder / CARHYNET_FILE} not found: the matcher trains and "
                                   "validates on this CAR-HyNet's descriptors "
                                   "(--carhynet_weights DIR)")
    return sha1[:12]


def describe_record(record: dict, model, fingerprint: str, device: str = "cpu",
                    tag: str = "desc", max_keypoints: int = 0) -> dict:
    """Add ``{tag}0/{tag}1`` (K,128) float16 CAR-HyNet descriptors of a pair record's patches
    (the strongest ``max_keypoints`` per side; 0 = all) and their stamp; returns the record."""
    from models.carhynet import describe_patches
    for k in ("0", "1"):
        patches = record[f"patches{k}"]
        patches = (patches[:max_keypoints] if max_keypoints else patches).astype(np.float32) / 255
        record[f"{tag}{k}"] = describe_patches(model, patches, device).astype(np.float16)
    record[f"{tag}_carhynet"] = np.array(fingerprint)
    record[f"{tag}_keypoints"] = np.array(max_keypoints, np.int64)
    return record


# What np.load raises for a cached pair that is not a whole .npz (truncated, empty, other).
UNREADABLE_RECORD = (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError)


def readable_record(path: Path) -> bool:
    """Does ``path`` open as an .npz? Its directory is at the end of the file, so a truncated
    one fails here, without reading the arrays (megabytes of patches per pair)."""
    try:
        with np.load(path) as z:
            return bool(z.files)
    except UNREADABLE_RECORD:
        return False


def read_record(path: Path, keys: tuple[str, ...] | None = None) -> dict:
    """A cached pair's arrays (only ``keys``, when given); a DatasetError naming the file when
    they do not read."""
    try:
        with np.load(path) as z:
            return {k: z[k] for k in (z.files if keys is None else keys)}
    except UNREADABLE_RECORD as exc:
        raise DatasetError(f"cached pair {path} is unreadable ({type(exc).__name__}: truncated "
                           f"or not an .npz): delete it, and the cache build makes it again"
                           ) from None


def has_descriptors(path: Path, fingerprint: str, max_keypoints: int, tag: str = "desc") -> bool:
    """Does this cached pair hold descriptors of that network for that many keypoints? An
    unreadable file, or one described before the stamp existed, answers False."""
    try:
        with np.load(path) as z:
            names = set(z.files)
            if not {f"{tag}0", f"{tag}1", f"{tag}_carhynet", f"{tag}_keypoints"} <= names:
                return False
            return str(z[f"{tag}_carhynet"]) == fingerprint and \
                int(z[f"{tag}_keypoints"]) == max_keypoints
    except UNREADABLE_RECORD:
        return False


def save_record(record: dict, target: Path) -> None:
    """Write a pair record atomically (a reader never sees half a file), through a temporary
    file of this writer's own: two processes filling one cache (grow_pair_cache beside a
    train.py) shared one 'NNNNNN.tmp.npz', and the second rename failed."""
    from common.atomic_files import atomic_write, npz_writer
    atomic_write(target, npz_writer(**record))


def _describe_files(job) -> int:
    files, weights_dir, device, tag, max_keypoints, threads = job
    import torch
    from models.weights import load_carhynet
    if threads:
        torch.set_num_threads(threads)
    model = load_carhynet(weights_dir, device)
    fingerprint = carhynet_fingerprint(weights_dir)
    for path in files:
        record = read_record(path)
        save_record(describe_record(record, model, fingerprint, device, tag, max_keypoints), path)
    return len(files)


def add_descriptors(files: list[Path], weights_dir, device: str = "cpu", tag: str = "desc",
                    max_keypoints: int = 0, workers: int = 1) -> int:
    """Append CAR-HyNet descriptors ``{tag}0/{tag}1`` (float16) to the given cached pairs.

    The CAR-HyNet of ``weights_dir`` is used. max_keypoints > 0 describes only the strongest K
    keypoints of each image (the cache stores them strongest first), which is all a matcher
    trained with K keypoints reads. workers > 1 splits the files over processes (1 thread each).
    """
    files = [Path(f) for f in files]
    if workers <= 1 or device != "cpu":
        return _describe_files((files, weights_dir, device, tag, max_keypoints, 0))
    jobs = [(files[w::workers], weights_dir, device, tag, max_keypoints, 1) for w in range(workers)]
    with mp.get_context("spawn").Pool(workers) as pool:
        return sum(pool.map(_describe_files, jobs))

"""`device_run pack` (here): training images that fit the device tool's upload.

Never a held-out or validation image: the split is train.py's.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from matching.cli import folder_error

PACK_SIZE = (640, 480)             # the matcher's training size (train.py --size)


def pack(data: str, out: Path, max_mib: float, seed: int, heldout: int, val: int,
         split_seed: int, quality: int) -> dict:
    """Copy a seeded sample of the *training* split of ``data`` into ``out`` until ``max_mib``.

    Each image is shrunk (never enlarged) to the smallest size that still covers 640x480 on
    both axes, so training's own resize to 640x480 never upsamples, and stored as JPEG.
    The split is train.py's (same held-out / val counts and seed): no held-out or validation
    image is ever packed. Returns the manifest also written to ``out/manifest.json``.
    ``out`` is replaced whole, so it must be new or an earlier pack, and must not hold the
    source; the pack is built in OUT.partial, which an error or Ctrl-C removes again.
    """
    from datasets.split import split_images
    from datasets.images import list_images
    check_pack_out(out, Path(data))
    listing = list_images(data)
    check_sources_outside(out, listing.paths)
    train = split_images(listing.paths, heldout, val, split_seed)["train"]
    order = np.random.default_rng(seed).permutation(len(train))
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir(parents=True)
        files, used = pack_images([train[i] for i in order], tmp, max_mib, quality)
        manifest = {"data": str(data),
                    "split": {"heldout": heldout, "val": val, "seed": split_seed},
                    "train_images": len(train), "packed": len(files), "bytes": used,
                    "quality": quality, "files": files}
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
        shutil.rmtree(out, ignore_errors=True)
        tmp.rename(out)
    except BaseException:         # an error or Ctrl-C: no half-written pack left behind
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def pack_images(sources: list[Path], folder: Path, max_mib: float, quality: int
                ) -> tuple[list[dict], int]:
    """``sources`` in order, shrunk and JPEG-encoded into ``folder`` until ``max_mib``;
    returns (manifest entries, bytes). Packing nothing is a DatasetError: a run on an empty
    pack would fail only on the device."""
    import cv2
    from datasets.errors import DatasetError
    from datasets.images import read_image
    budget, used, files, too_big = max_mib * 2 ** 20, 0, [], None
    for source in sources:
        try:       # as training reads it: a cut-off JPEG is skipped, without libjpeg's line
            image = read_image(source)
        except DatasetError:
            continue
        h, w = image.shape[:2]
        scale = min(1.0, max(PACK_SIZE[0] / w, PACK_SIZE[1] / h))
        if scale < 1.0:
            image = cv2.resize(image, (round(w * scale), round(h * scale)),
                               interpolation=cv2.INTER_AREA)
        ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok or used + len(encoded) > budget:
            too_big = f"{source.name} ({len(encoded) / 2 ** 20:.2f} MiB as JPEG)" if ok else None
            break
        name = f"{len(files):04d}_{source.stem}.jpg"
        (folder / name).write_bytes(encoded.tobytes())
        used += len(encoded)
        files.append({"file": name, "source": source.name})
    if not files:
        why = f"the first image, {too_big}, exceeds --max_mib {max_mib:g}" if too_big else \
            f"none of the {len(sources)} training images could be read or encoded"
        raise DatasetError(f"nothing to pack: {why}")
    return files, used


def check_output_dir(path: Path, flag: str) -> None:
    """ValueError unless ``path`` is a folder or can be made one: no file in the way, neither
    ``path`` itself nor a parent (mkdir would fail half-way, after other work)."""
    problem = folder_error(flag, path)
    if problem:
        raise ValueError(problem)


def _inside(path: Path, folder: Path) -> bool:
    """``path`` is ``folder`` or lies under it (absolute spellings compared, no file access)."""
    path, folder = Path(os.path.abspath(path)), Path(os.path.abspath(folder))
    return path == folder or folder in path.parents


def check_pack_out(out: Path, data: Path) -> None:
    """ValueError unless ``out`` may be replaced whole: a new folder or an earlier pack (with
    its manifest.json), not the source, and with no file where OUT.partial goes. Anything
    else there (photos, a run) would be deleted without a word."""
    check_output_dir(out, "--out")
    if _inside(data, out):
        raise ValueError(f"--out {out} holds the source --data {data}: packing would delete it")
    if out.is_dir() and not (out / "manifest.json").is_file():
        raise ValueError(f"--out {out} is a folder but not an earlier pack (no manifest.json); "
                         f"pack replaces it whole, so name a new folder")
    partial = out.with_name(out.name + ".partial")
    if partial.exists() and not partial.is_dir():
        raise ValueError(f"--out {out}: {partial}, where the pack is built, is a file")


def check_sources_outside(out: Path, paths: list[Path]) -> None:
    """ValueError if a listed image lies in ``out`` (a list file may point there): replacing
    ``out`` would delete the images being packed."""
    for path in paths:
        if _inside(path, out):
            raise ValueError(f"--out {out} holds the source image {path}: packing would "
                             f"delete it")

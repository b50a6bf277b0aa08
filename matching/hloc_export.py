"""A --pairs batch's matches in hloc's h5 layout, so they feed hloc's COLMAP reconstruction.

    python match.py --pairs pairs.txt --input_dir images/ --output_dir out/ --hloc

writes, from the batch's per-pair .npz files (those matched now and those a rerun skipped):
  out/features.h5  one group per image, named as in the pairs file: ``keypoints`` (N,2) float32
                   in the image's pixels (OpenCV's convention: the top-left pixel's centre is
                   (0, 0), as hloc stores them), ``image_size`` (2,) int32 (W, H).
  out/matches.h5   one group per pair, ``<name0>/<name1>`` with '/' inside a name written
                   '-' (hloc's names_to_pair): ``matches0`` (N,) int32 index into image 1's
                   keypoints or -1, ``matching_scores0`` (N,) float32.
hloc then imports them, e.g. ``hloc.reconstruction.main(sfm_dir, images, pairs, features,
matches)``. Every match is written, as hloc's matchers write theirs; GIMS's RANSAC inliers stay
in the .npz files, since hloc verifies geometry itself.

An image keeps one keypoint set across its pairs (hloc's features are per image). The batch
gives the same image the same keypoints in every pair; a set that differs (outputs of runs with
other settings mixed in one folder) is an error naming the image, never a silent pick.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from common.atomic_files import atomic_write_together

FEATURES_FILE = "features.h5"
MATCHES_FILE = "matches.h5"


def pair_key(name0: str, name1: str) -> str:
    """hloc's name of a pair's group: the two image names, '/' inside each written '-'."""
    return "/".join((name0.replace("/", "-"), name1.replace("/", "-")))


def write_hloc(jobs, output_dir: str | Path, image_sizes: dict[str, tuple[int, int]]) -> int:
    """Write features.h5 and matches.h5 for the jobs whose .npz exists in ``output_dir``.

    jobs: matching.batch.PairJob list; image_sizes: image name -> (W, H) of the images read.
    Returns the number of pairs written. Raises ValueError on conflicting keypoint sets.
    """
    out = Path(output_dir)
    keypoints, sizes, pairs = {}, {}, {}
    for job in jobs:
        npz = out / job.npz_name
        if not npz.is_file():
            continue                        # the pair failed: matches.csv says why
        with np.load(npz) as z:
            for name, key in ((job.name0, "keypoints0"), (job.name1, "keypoints1")):
                _add_keypoints(keypoints, name, np.asarray(z[key], np.float32))
            pairs[pair_key(job.name0, job.name1)] = (np.asarray(z["matches"], np.int32),
                                                     np.asarray(z["match_confidence"], np.float32))
        for name, image in ((job.name0, job.image0), (job.name1, job.image1)):
            sizes[name] = image_sizes.get(name) or _read_size(image)
    # the two files appear together: hloc reads each pair's matches against the features
    atomic_write_together([(out / FEATURES_FILE, lambda tmp: _write_features(tmp, keypoints, sizes)),
                           (out / MATCHES_FILE, lambda tmp: _write_matches(tmp, pairs))])
    return len(pairs)


def _add_keypoints(keypoints: dict, name: str, kpts: np.ndarray) -> None:
    if name not in keypoints:
        keypoints[name] = kpts
    elif not np.array_equal(keypoints[name], kpts):
        raise ValueError(f"{name} has different keypoints in two pairs' outputs (runs with "
                         f"other settings in one --output_dir?); hloc needs one set per image: "
                         f"rerun with --overwrite")


def _read_size(path: Path) -> tuple[int, int]:
    import warnings
    from matching.io import BitDepthWarning, load_image
    with warnings.catch_warnings():  # the match already said how the image was read
        warnings.simplefilter("ignore", BitDepthWarning)
        h, w = load_image(path).shape[:2]
    return w, h


def _write_features(tmp: str, keypoints: dict, sizes: dict) -> None:
    import h5py
    with h5py.File(tmp, "w") as f:
        for name, kpts in keypoints.items():
            group = f.require_group(name)
            group.create_dataset("keypoints", data=kpts)
            group.create_dataset("image_size", data=np.asarray(sizes[name], np.int32))


def _write_matches(tmp: str, pairs: dict) -> None:
    import h5py
    with h5py.File(tmp, "w") as f:
        for key, (matches0, scores0) in pairs.items():
            group = f.require_group(key)
            group.create_dataset("matches0", data=matches0)
            group.create_dataset("matching_scores0", data=scores0)

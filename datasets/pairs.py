"""Synthetic training pairs: a photograph and its warp by a random homography (reference §4.1).

Per pair: draw H at the image's original resolution → `cv2.warpPerspective` at the same size →
resize both images to `size` (INTER_AREA) → rescale H → optional photometric augmentation of
each image independently. The returned H maps image-0 pixels to image-1 pixels of the *output*
images (pixel centres at integer coordinates, see datasets/homographies.py).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np
import torch

from .errors import DatasetError
from .homographies import (TRAIN_PRESET, HomographyPreset, resize_scale, sample_homography,
                           scale_homography)
from .images import ImageListing, list_images, read_image
from .photometric import PhotometricConfig, photometric_augment

__all__ = ["ImagePair", "make_pair", "warp_and_resize", "resize_short_side", "HomographyPairDataset", "list_images"]

MAX_UNREADABLE_RETRIES = 10  # images tried after an unreadable one before giving up


@dataclass
class ImagePair:
    """image0, image1: (H, W, 3) uint8 BGR; H: (3, 3) float64 image 0 → image 1 pixels.

    Unpacks like a tuple: `image0, image1, H = pair`.
    """

    image0: np.ndarray
    image1: np.ndarray
    H: np.ndarray

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter((self.image0, self.image1, self.H))


def warp_and_resize(image: np.ndarray, H: np.ndarray, size: tuple[int, int] | None,
                    interpolation: int, half_pixel: bool = True) -> ImagePair:
    """Warp at the original resolution, then resize both views to size (W, H).

    Args:
        image: (h, w, 3) uint8 original image.
        H: (3, 3) homography in original pixels.
        size: output (W, H), or None to keep the original size.
        interpolation: cv2 flag for the resize (INTER_AREA for training, INTER_LINEAR for eval).
        half_pixel: see homographies.scaling_matrix.
    Returns:
        ImagePair with the homography expressed in output pixels.
    """
    h, w = image.shape[:2]
    warped = cv2.warpPerspective(image, H, (w, h))
    if size is None or tuple(size) == (w, h):
        return ImagePair(image, warped, np.asarray(H, dtype=np.float64))
    s = resize_scale((w, h), tuple(size))
    image0 = cv2.resize(image, tuple(size), interpolation=interpolation)
    image1 = cv2.resize(warped, tuple(size), interpolation=interpolation)
    return ImagePair(image0, image1, scale_homography(H, s, s, half_pixel=half_pixel))


def resize_short_side(pair: ImagePair, short: int) -> ImagePair:
    """Resize each image so that its shorter side is ``short`` px (each its own factor: the two
    views of a real pair may differ in size), with H re-expressed in the resized pixels."""
    def resized(image):
        h, w = image.shape[:2]
        s = short / min(h, w)
        size = (max(1, round(w * s)), max(1, round(h * s)))
        # INTER_AREA averages when shrinking (no aliasing); it is bilinear when enlarging.
        return cv2.resize(image, size, interpolation=cv2.INTER_AREA), resize_scale((w, h), size)

    image0, s0 = resized(pair.image0)
    image1, s1 = resized(pair.image1)
    return ImagePair(image0, image1, scale_homography(pair.H, s0, s1))


def make_pair(image_bgr: np.ndarray, H_or_rng: np.ndarray | np.random.Generator,
              preset: HomographyPreset = TRAIN_PRESET, size: tuple[int, int] | None = (640, 480),
              photometric: bool = False, rng: np.random.Generator | None = None,
              photometric_config: PhotometricConfig = PhotometricConfig(),
              interpolation: int = cv2.INTER_AREA, half_pixel: bool = True) -> ImagePair:
    """Make one training pair from a photograph.

    Args:
        image_bgr: (h, w, 3) uint8 BGR original.
        H_or_rng: a (3, 3) homography in original pixels, or a generator to draw one from `preset`.
        size: output (W, H); None keeps the original size.
        photometric: augment each output image independently.
        rng: generator for the augmentation; defaults to H_or_rng when that is a generator.
        half_pixel: pixel-centre-exact H rescaling; False gives the reference's plain diag.
    Returns:
        ImagePair(image0, image1, H) in output pixels.
    """
    h, w = image_bgr.shape[:2]
    if isinstance(H_or_rng, np.random.Generator):
        rng = H_or_rng if rng is None else rng
        H = sample_homography(w, h, preset, H_or_rng)
    else:
        H = np.asarray(H_or_rng, dtype=np.float64)
    pair = warp_and_resize(image_bgr, H, size, interpolation, half_pixel)
    if photometric:
        if rng is None:
            raise ValueError("photometric augmentation needs a generator (rng)")
        pair.image0 = photometric_augment(pair.image0, rng, photometric_config)
        pair.image1 = photometric_augment(pair.image1, rng, photometric_config)
    return pair


class HomographyPairDataset(torch.utils.data.Dataset):
    """Training pairs from a folder, COCO root or list file; one pair per image.

    The pair of item i depends only on (seed, epoch, i), not on worker or access order, so
    results reproduce across DataLoader settings. Call `set_epoch` to draw new pairs per epoch.

    Items are dicts:
        image0, image1: (H, W, 3) uint8 BGR tensors (channels-last, ready for cv2/SIFT);
        H_0to1: (3, 3) float64 tensor, image-0 → image-1 pixels;
        index: int; path: str (the image actually used).
    """

    def __init__(self, source: str | Path | ImageListing | Sequence[str | Path],
                 preset: HomographyPreset = TRAIN_PRESET, size: tuple[int, int] = (640, 480),
                 photometric: bool = True, seed: int = 0,
                 photometric_config: PhotometricConfig = PhotometricConfig()):
        if isinstance(source, (str, Path)):
            source = list_images(source)
        self.paths = list(source.paths if isinstance(source, ImageListing) else map(Path, source))
        if not self.paths:
            raise DatasetError("HomographyPairDataset got no images")
        self.preset, self.size, self.photometric = preset, tuple(size), photometric
        self.photometric_config = photometric_config
        self.seed, self.epoch = int(seed), 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.paths)

    def _read(self, index: int) -> tuple[np.ndarray, Path]:
        """Read image `index`; an unreadable file falls through to the next ones, in order."""
        tries = min(MAX_UNREADABLE_RETRIES + 1, len(self.paths))
        for k in range(tries):
            path = self.paths[(index + k) % len(self.paths)]
            try:
                return read_image(path), path
            except DatasetError:
                warnings.warn(f"skipping unreadable image {path}", RuntimeWarning, stacklevel=3)
        raise DatasetError(f"no readable image among the {tries} starting at index {index}")

    def __getitem__(self, index: int) -> dict:
        rng = np.random.default_rng([self.seed, self.epoch, int(index)])
        image, path = self._read(int(index))
        pair = make_pair(image, rng, self.preset, self.size, self.photometric, rng,
                         self.photometric_config)
        return {"image0": torch.from_numpy(np.ascontiguousarray(pair.image0)),
                "image1": torch.from_numpy(np.ascontiguousarray(pair.image1)),
                "H_0to1": torch.from_numpy(pair.H),
                "index": int(index), "path": str(path)}

"""Photometric augmentation of training images, in numpy/cv2 (reference §4.1).

The reference uses albumentations with this structure, applied to each image of a pair
independently:

    with prob 0.65:
        with prob 0.6: one of  brightness ±0.4 (weight 0.6) | contrast ±0.3 (weight 0.7)
        with prob 0.5: one of  motion blur       (weight 0.5) | Gaussian noise   (weight 0.6)

Inside a "one of" the transform is picked with probability proportional to its weight and then
always applied (albumentations' OneOf semantics). The transforms, re-implemented here:

* brightness: add β·255, β ~ U(-0.4, 0.4);
* contrast:   multiply by α ~ U(0.7, 1.3);
* motion blur: a normalised line kernel of odd length k ∈ {3, 5, 7} at a random angle;
* Gaussian noise: per-pixel, per-channel N(0, σ²) with σ² ~ U(10, 50) (grey levels²).

Results are rounded and clipped to uint8.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class PhotometricConfig:
    """Probabilities and ranges of the augmentation (defaults: the reference's)."""

    p_any: float = 0.65            # whole pipeline
    p_tone: float = 0.6            # brightness-or-contrast group
    w_brightness: float = 0.6
    w_contrast: float = 0.7
    p_degrade: float = 0.5         # blur-or-noise group
    w_blur: float = 0.5
    w_noise: float = 0.6
    brightness: float = 0.4        # β range, fraction of 255
    contrast: float = 0.3          # α range around 1
    blur_sizes: tuple[int, ...] = (3, 5, 7)
    noise_var: tuple[float, float] = (10.0, 50.0)


def adjust_brightness(image: np.ndarray, beta: float) -> np.ndarray:
    """Add beta·255 to every value; (H, W, C) uint8 in and out."""
    return _to_uint8(image.astype(np.float32) + beta * 255.0)


def adjust_contrast(image: np.ndarray, alpha: float) -> np.ndarray:
    """Multiply every value by alpha; (H, W, C) uint8 in and out."""
    return _to_uint8(image.astype(np.float32) * alpha)


def motion_blur_kernel(size: int, angle: float) -> np.ndarray:
    """(size, size) float32 kernel: a line through the centre at `angle` radians, summing to 1."""
    kernel = np.zeros((size, size), np.float32)
    c, r = (size - 1) / 2, (size - 1) / 2
    dx, dy = r * np.cos(angle), r * np.sin(angle)
    p0 = (int(round(c - dx)), int(round(c - dy)))
    p1 = (int(round(c + dx)), int(round(c + dy)))
    cv2.line(kernel, p0, p1, 1.0, thickness=1)
    return kernel / kernel.sum()


def motion_blur(image: np.ndarray, size: int, angle: float) -> np.ndarray:
    """Convolve with a motion-blur line kernel; (H, W, C) uint8 in and out."""
    return cv2.filter2D(image, -1, motion_blur_kernel(size, angle), borderType=cv2.BORDER_REFLECT_101)


def gaussian_noise(image: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Add N(0, sigma²) noise to every value; (H, W, C) uint8 in and out."""
    noise = rng.normal(0.0, sigma, size=image.shape).astype(np.float32)
    return _to_uint8(image.astype(np.float32) + noise)


def _to_uint8(values: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(values), 0, 255).astype(np.uint8)


def _pick(rng: np.random.Generator, w_first: float, w_second: float) -> bool:
    """True for the first option of a OneOf, with probability w_first / (w_first + w_second)."""
    return rng.random() < w_first / (w_first + w_second)


def photometric_augment(image: np.ndarray, rng: np.random.Generator,
                        config: PhotometricConfig = PhotometricConfig()) -> np.ndarray:
    """Randomly change the tone and quality of one image.

    Args:
        image: (H, W, 3) uint8 BGR.
        rng: source of randomness (the same state gives the same result).
    Returns:
        (H, W, 3) uint8, a new array (the input is not modified).
    """
    out = image.copy()
    if rng.random() >= config.p_any:
        return out
    if rng.random() < config.p_tone:
        if _pick(rng, config.w_brightness, config.w_contrast):
            out = adjust_brightness(out, rng.uniform(-config.brightness, config.brightness))
        else:
            out = adjust_contrast(out, rng.uniform(1 - config.contrast, 1 + config.contrast))
    if rng.random() < config.p_degrade:
        if _pick(rng, config.w_blur, config.w_noise):
            out = motion_blur(out, int(rng.choice(config.blur_sizes)), rng.uniform(0, np.pi))
        else:
            out = gaussian_noise(out, float(np.sqrt(rng.uniform(*config.noise_var))), rng)
    return out

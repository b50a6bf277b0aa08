"""Reading images and writing results safely.

Every image becomes BGR uint8 (H,W,3): grey is expanded, alpha dropped, 16-bit scaled to 8-bit
(over the smaller bit depth its values fit in, for 10-, 12- and 14-bit files), float read as
0..1; any other array is an ImageError that names the image.
save_image writes through common.atomic_files, as every output of this project is written: to a
temporary file beside the target, renamed into place, so that a failed or interrupted run never
leaves a half-written file.
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path

import cv2
import numpy as np

from common.atomic_files import atomic_write
from matching.cli import between

MIN_SIDE = 64        # smaller images hold too little for a 64x64 patch recipe
MAX_SIDE = 1600      # larger images are downscaled before matching (coordinates stay in input px)
# The largest side one may ask to match or train at (--resize, --eval_size, --size). SIFT
# doubles the image first: 4096 x 3072 peaks at 3.3 GB (ssn, measured), so 8192 x 6144 would
# be about 13 GB (four times the area, extrapolated); --resize 100000 asked for 22.5 GB at once.
MAX_RESIZE = 8192
# (test, wording) of a side length to match or train at: the flags' range (matching.cli)
SIDE_RANGE = between(MIN_SIDE, MAX_RESIZE)


READ_FLAGS = cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR   # applies the EXIF orientation


class ImageError(ValueError):
    """An input image is missing, unreadable, or unusable."""


# Float pixels up to this far outside [0, 1] are clipped: resampling rings past the range (a
# float TIFF that OpenCV wrote and read back spans [-0.001, 1.014]). Beyond it the image is on
# another scale (0..255, or mean/std-normalised), which clipping would turn to white or black.
FLOAT_SLACK = 0.25


def to_bgr_uint8(image: np.ndarray, name: str = "image") -> np.ndarray:
    """Any grey / BGR / BGRA array of 8 or 16 bits (or float in [0,1]) -> (H,W,3) uint8 BGR.

    What cannot be read that way is an ImageError that names ``name``, never a silent guess: a
    float image on a 0..255 scale would otherwise clip to white and give no keypoints.
    """
    if not isinstance(image, np.ndarray):
        raise ImageError(f"{name}: {_not_an_array(image)}")
    if image.size == 0:              # before cvtColor, whose own error names no image
        raise ImageError(f"{name}: empty image array, shape {image.shape}")
    if not image.dtype.isnative:     # big-endian pixels (a FITS or raw reader's): same values
        image = image.astype(image.dtype.newbyteorder("="))
    if image.dtype == np.uint16:
        image = _uint16_to_uint8(image, name)
    elif image.dtype in (np.float16, np.float32, np.float64):
        image = (np.clip(_unit_float(image, name), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise ImageError(f"{name}: unsupported pixel type {image.dtype} (uint8, uint16 or "
                         f"float in [0, 1])")
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.ndim == 3 and image.shape[2] == 1:
        return cv2.cvtColor(image[:, :, 0], cv2.COLOR_GRAY2BGR)
    if image.ndim == 3 and image.shape[2] == 4:
        return np.ascontiguousarray(image[:, :, :3])
    if image.ndim == 3 and image.shape[2] == 3:
        return image
    raise ImageError(f"{name}: unsupported image shape {image.shape} (H x W, or H x W x 1, 3 "
                     f"or 4 channels)")


# Bit depths of the sensors whose 16-bit files hold fewer bits (10-, 12-, 14-bit raw and
# machine-vision cameras write their values unshifted, so 0..4095 in a 0..65535 container).
SENSOR_BITS = (8, 10, 12, 14, 16)


class BitDepthWarning(UserWarning):
    """A 16-bit image was read at the smaller bit depth its values fit in."""


def _uint16_to_uint8(image: np.ndarray, name: str) -> np.ndarray:
    """uint16 -> uint8 over the smallest sensor depth that holds the image's values.

    Read over the full 0..65535 range, a 12-bit image would span 0..15 in 8 bits: 16 grey levels,
    too dark and too coarse for SIFT (498 keypoints instead of 2,587 on a 10-bit photograph).
    Reading it as 12-bit is a fixed scale per image, so it keeps the image's own tones; it says so
    in a BitDepthWarning, since a dark full 16-bit image is brightened the same way.
    """
    peak = int(image.max()) if image.size else 0
    bits = next(b for b in SENSOR_BITS if peak < 2 ** b)
    if bits < 16:
        warnings.warn(f"{name}: 16-bit pixels all below {2 ** bits}; read as {bits}-bit",
                      BitDepthWarning, stacklevel=3)
    return (image.astype(np.float32) * (255.0 / (2 ** bits - 1)) + 0.5).astype(np.uint8)


def _not_an_array(image) -> str:
    """Why ``image`` is not an image array, and what to pass instead."""
    if image is None:
        return "got None (cv2.imread returns None for a file it cannot read)"
    if type(image).__module__.startswith("torch"):
        return ("got a torch tensor; pass a numpy array, H x W x 3 BGR as cv2.imread gives "
                "(tensor.permute(1, 2, 0).cpu().numpy() for a C x H x W one)")
    return f"expected a numpy array, got {type(image).__name__}"


def _unit_float(image: np.ndarray, name: str) -> np.ndarray:
    """``image`` itself when its values are finite and within [0, 1], give or take FLOAT_SLACK."""
    if image.size == 0:
        return image
    if not np.isfinite(image).all():
        raise ImageError(f"{name}: NaN or infinite pixels")
    low, high = float(image.min()), float(image.max())
    if low < -FLOAT_SLACK or high > 1 + FLOAT_SLACK:
        hint = " (divide a 0..255 image by 255)" if high > 1 + FLOAT_SLACK and low >= -1 else ""
        raise ImageError(f"{name}: float pixels span [{low:g}, {high:g}]; a float image is "
                         f"read as 0..1{hint}")
    return image


def check_size(image: np.ndarray, name: str = "image") -> None:
    h, w = image.shape[:2]
    if min(h, w) < MIN_SIDE:
        raise ImageError(f"{name} is {w}x{h} px; at least {MIN_SIDE} px per side is needed")


def load_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image file as (H,W,3) BGR uint8, or raise ImageError with a one-line reason.

    Turned upright by its EXIF orientation, as cv2.imread and the training and evaluation
    loaders (datasets.images.read_image) read it; IMREAD_UNCHANGED would keep the stored frame,
    so a phone's portrait photograph came out on its side, in other pixels than the API's.
    """
    path = Path(path)
    if not path.exists():
        raise ImageError(f"image not found: {path}")
    if not path.is_file():
        raise ImageError(f"not a file: {path}")
    data = np.fromfile(str(path), dtype=np.uint8)
    # any depth (16-bit, float) and any channel count, but not the alpha, which is dropped anyway
    image = quiet_imdecode(data, READ_FLAGS) if data.size else None
    if image is None:
        raise ImageError(f"cannot decode {path} as an image")
    image = to_bgr_uint8(image, str(path))
    check_size(image, str(path))
    return image


def quiet_imdecode(data: np.ndarray, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray | None:
    """cv2.imdecode without OpenCV's own log line for a truncated file: the caller's
    one-line error says the same. The level is process-wide, so two threads decoding at once
    could leave it lowered; every caller in this project reads its images on one thread."""
    level = cv2.getLogLevel()
    cv2.setLogLevel(1)   # fatal only: OpenCV 4.11 logs a cut-off file as an ERROR line
    try:
        return cv2.imdecode(data, flags)
    finally:
        cv2.setLogLevel(level)


def save_image(path: str | os.PathLike, image: np.ndarray) -> None:
    path = Path(path)
    ext = path.suffix.lower() or ".png"

    def write(tmp):
        ok, buf = cv2.imencode(ext, image)
        if not ok:
            raise ImageError(f"cannot encode an image as {ext}")
        buf.tofile(tmp)
    atomic_write(path, write)

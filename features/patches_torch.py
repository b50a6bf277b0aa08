"""The patch recipe of ``features/patches.py`` on a torch device (for GPUs).

Same recipe, same geometry (``patch_affines``): 64x64 bicubic samples (cubic kernel a = -0.75,
as OpenCV's INTER_CUBIC; taps outside the image read 0, as BORDER_CONSTANT), a 2x2 average to
32x32, /255, clipped to [0,1]. The sampler is ``torch.nn.functional.grid_sample`` over all the
patches of one pyramid level at once, so a GPU runs the whole level in a few kernels.

Differences from the OpenCV path are rounding only: OpenCV quantises sample positions to 1/32 px,
grid_sample does not (tests/test_frontend.py bounds the difference). On a CPU the OpenCV path is
the faster one, so ``extract_patches(..., device="cpu")`` keeps using it.

Output: (N, C, 32, 32) float32 numpy, BGR channel order, in the input keypoints' order.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from features.patches import RAW_SIZE, _as_colour, plan_by_level
from features.pyramid import GaussianPyramid
from features.sift import Keypoints

CHUNK = 4096  # patches per grid_sample call: the (CHUNK*64, 64, 2) grid is 134 MB in float32


def extract_patches_torch(pyr: GaussianPyramid, kpts: Keypoints, device: str = "cuda") -> np.ndarray:
    """(N,C,32,32) float32 patches sampled on ``device`` (see module docstring)."""
    out, affine, _, levels = plan_by_level(pyr, kpts)
    with torch.no_grad():
        for image, members in levels:
            level = _level_tensor(image, device)
            for s in range(0, len(members), CHUNK):
                part = members[s:s + CHUNK]
                out[part] = _sample(level, affine[part]).cpu().numpy()
    return out


def _level_tensor(image: np.ndarray, device: str) -> torch.Tensor:
    """(H,W,C) float32 numpy level -> (1,C,H,W) tensor on ``device``."""
    img = torch.from_numpy(np.ascontiguousarray(_as_colour(image), dtype=np.float32))
    return img.to(device).permute(2, 0, 1).unsqueeze(0)


def sampling_grid(affine: np.ndarray, height: int, width: int, device: str) -> torch.Tensor:
    """grid_sample grid (1, n*64, 64, 2) of every 64x64 patch pixel's source position.

    Patch i fills rows i*64 .. i*64+63. Positions are normalised for align_corners=True
    (-1 and 1 are the centres of the first and last pixel), so x_norm = 2x/(W-1) - 1.
    """
    inv = np.linalg.inv(affine[:, :, :2])                              # patch px -> source px
    origin = -np.einsum("nij,nj->ni", inv, affine[:, :, 2])            # source of patch (0,0)
    inv_t = torch.from_numpy(inv.astype(np.float32)).to(device)        # (n,2,2)
    origin_t = torch.from_numpy(origin.astype(np.float32)).to(device)  # (n,2)
    ramp = torch.arange(RAW_SIZE, dtype=torch.float32, device=device)
    v, u = torch.meshgrid(ramp, ramp, indexing="ij")                   # row, column of the patch
    # src[n, v, u, axis] = origin[n, axis] + inv[n, axis, 0] * u + inv[n, axis, 1] * v
    src = (origin_t[:, None, None, :]
           + inv_t[:, None, None, :, 0] * u[None, :, :, None]
           + inv_t[:, None, None, :, 1] * v[None, :, :, None])
    scale = torch.tensor([2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)], device=device)
    grid = src * scale - 1.0
    return grid.reshape(1, -1, RAW_SIZE, 2)


def _sample(level: torch.Tensor, affine: np.ndarray) -> torch.Tensor:
    """(n,C,32,32) patches of one level, on the level's device."""
    _, c, h, w = level.shape
    grid = sampling_grid(affine, h, w, str(level.device))
    raw = F.grid_sample(level, grid, mode="bicubic", padding_mode="zeros", align_corners=True)
    raw = raw.reshape(c, len(affine), RAW_SIZE, RAW_SIZE).transpose(0, 1)
    small = F.avg_pool2d(raw, 2)                  # what INTER_AREA does for an exact 2x reduction
    return (small * (1.0 / 255.0)).clamp_(0.0, 1.0)

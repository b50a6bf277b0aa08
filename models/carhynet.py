"""CAR-HyNet: HyNet with coordinate attention and SandGlass residual blocks, on colour patches.

Architecture as reference-implementation.md §1.6 describes it (1,346,633 parameters):

    patches (N,3,32,32) BGR in [0,1]
      layer1    FRN-TLU-Conv(3->32)-FRN-CoordAtt-TLU          32x32x32
      layer2    Conv(32->32)-FRN-CoordAtt-TLU  = x1            32x32x32
      + layer2_5 SandGlass(32): x = x1 + (x1 + conv(x1))       ("double residual", kept as is)
      layer3    Conv(32->64, s2)-FRN-TLU                       64x16x16
      layer4    Conv(64->64)-FRN-TLU = x1; + layer4_5 SandGlass(64) as above
      layer5    Conv(64->128, s2)-FRN-TLU                      128x8x8
      layer6    Conv(128->128)-FRN-TLU                         128x8x8
      layer7    Dropout-Conv8x8(128->128, no bias)-BN(affine=False)
    -> (N,128) L2-normalised descriptors
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

DESCRIPTOR_DIM = 128


class FRN(nn.Module):
    """Filter Response Normalisation: x / sqrt(mean_HW(x^2) + eps), then scale and shift."""

    def __init__(self, channels: int, eps: float = 1e-6):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(1, channels, 1, 1))
        self.bias = nn.Parameter(torch.zeros(1, channels, 1, 1))
        self.register_buffer("eps", torch.tensor([eps]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        nu2 = x.pow(2).mean(dim=(2, 3), keepdim=True)
        # weight * x / nu + bias as one fused multiply-add over x with an (N,C,1,1) factor:
        # one full-size pass instead of three, forward and backward (CPU training is
        # memory-bound on these elementwise ops; benchmarks/bench_carhynet_step.py).
        return torch.addcmul(self.bias, x, self.weight * torch.rsqrt(nu2 + self.eps.abs()))


class TLU(nn.Module):
    """Thresholded linear unit max(x, tau), tau learnable per channel."""

    def __init__(self, channels: int):
        super().__init__()
        self.tau = nn.Parameter(-torch.ones(1, channels, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.max(x, self.tau)


class HSwish(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * F.relu6(x + 3.0) / 6.0


class CoordAtt(nn.Module):
    """Coordinate attention: separate attention maps along H and along W."""

    def __init__(self, channels: int, reduction: int = 32):
        super().__init__()
        mip = max(8, channels // reduction)
        self.conv1 = nn.Conv2d(channels, mip, 1)
        self.bn1 = nn.BatchNorm2d(mip)
        self.act = HSwish()
        self.conv_h = nn.Conv2d(mip, channels, 1)
        self.conv_w = nn.Conv2d(mip, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[2:]
        pooled_h = x.mean(dim=3, keepdim=True)                      # (N,C,H,1)
        pooled_w = x.mean(dim=2, keepdim=True).transpose(2, 3)      # (N,C,W,1)
        y = self.act(self.bn1(self.conv1(torch.cat([pooled_h, pooled_w], dim=2))))
        y_h, y_w = torch.split(y, [h, w], dim=2)
        att_h = torch.sigmoid(self.conv_h(y_h))                     # (N,C,H,1)
        att_w = torch.sigmoid(self.conv_w(y_w.transpose(2, 3)))     # (N,C,1,W)
        return x * att_w * att_h


def conv_bn_relu6(cin: int, cout: int, kernel: int, groups: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, padding=kernel // 2, groups=groups, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU6(inplace=True))


def _hidden_dim(channels: int, expand_ratio: int, divisor: int = 16) -> int:
    """SandGlass reduces to channels/t, rounded up to a multiple of 16 (16 for C=32 and 64)."""
    hidden = int(np.ceil(channels / expand_ratio))
    return max(divisor, int(np.ceil(hidden / divisor)) * divisor)


class SandGlass(nn.Module):
    """MobileNeXt SandGlass block with coordinate attention; stride 1, identity residual."""

    def __init__(self, channels: int, expand_ratio: int = 6):
        super().__init__()
        hidden = _hidden_dim(channels, expand_ratio)
        self.conv = nn.Sequential(
            conv_bn_relu6(channels, channels, 3, groups=channels),           # depthwise
            CoordAtt(channels),
            nn.Conv2d(channels, hidden, 1, bias=False), nn.BatchNorm2d(hidden),  # linear reduce
            conv_bn_relu6(hidden, channels, 1),                              # expand
            nn.Conv2d(channels, channels, 3, padding=1, groups=channels, bias=False),
            nn.BatchNorm2d(channels),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv(x)


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=True)


class CARHyNet(nn.Module):
    """(N,3,32,32) patches in [0,1] -> (N,128) unit descriptors."""

    def __init__(self, dim_desc: int = DESCRIPTOR_DIM, drop_rate: float = 0.2):
        super().__init__()
        self.layer1 = nn.Sequential(FRN(3), TLU(3), _conv(3, 32), FRN(32), CoordAtt(32), TLU(32))
        self.layer2 = nn.Sequential(_conv(32, 32), FRN(32), CoordAtt(32), TLU(32))
        self.layer2_5 = SandGlass(32)
        self.layer3 = nn.Sequential(_conv(32, 64, 2), FRN(64), TLU(64))
        self.layer4 = nn.Sequential(_conv(64, 64), FRN(64), TLU(64))
        self.layer4_5 = SandGlass(64)
        self.layer5 = nn.Sequential(_conv(64, 128, 2), FRN(128), TLU(128))
        self.layer6 = nn.Sequential(_conv(128, 128), FRN(128), TLU(128))
        self.layer7 = nn.Sequential(nn.Dropout(drop_rate), nn.Conv2d(128, dim_desc, 8, bias=False),
                                    nn.BatchNorm2d(dim_desc, affine=False))

    def raw_descriptors(self, patches: torch.Tensor) -> torch.Tensor:
        """Unnormalised (N,128) output; HyNet's loss penalises its norm."""
        x1 = self.layer2(self.layer1(patches))
        x = x1 + self.layer2_5(x1)          # double residual: 2*x1 + conv(x1), as the reference
        x = self.layer3(x)
        x1 = self.layer4(x)
        x = x1 + self.layer4_5(x1)
        x = self.layer7(self.layer6(self.layer5(x)))
        return x.flatten(1)

    def forward(self, patches: torch.Tensor, raw: bool = False) -> torch.Tensor:
        """raw=True returns the unnormalised output (for the training loss)."""
        out = self.raw_descriptors(patches)
        if raw:
            return out
        return out / torch.sqrt(out.pow(2).sum(dim=1, keepdim=True) + 1e-10)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# Patches per inference batch on the CPU. A batch's activations (32x32x32 floats a patch,
# 4 MB at 32) should stay in cache across CAR-HyNet's many elementwise ops: 512 measured
# 2.2-2.6x slower per patch than 128 (session 15's host), and 128 1.3-1.8x slower than 32
# (session 51's; benchmarks/bench_frontend.py --batch_sizes). GPUs want big batches.
# Inference only: channels-last made a training step (forward, backward, Adam; 512 patches)
# 1.6x slower in fp32 and 2.7x in bf16 here, so train.py's models stay NCHW.
CPU_BATCH = 32
GPU_BATCH = 1024


def cpu_inference_layout(model: nn.Module) -> nn.Module:
    """``model`` with its convolution weights channels-last (in place), the layout
    describe_patches gives its CPU batches: 5-15 % faster than NCHW weights beside them, the
    same descriptors to 3e-7 (benchmarks/bench_frontend.py --batch_sizes). Inference only."""
    return model.to(memory_format=torch.channels_last)


PATCH_SHAPE = (3, 32, 32)


@torch.no_grad()
def describe_patches(model: CARHyNet, patches: np.ndarray, device: str = "cpu",
                     batch_size: int | None = None) -> np.ndarray:
    """Batched inference: (N,3,32,32) float in [0,1] (array or tensor) -> (N,128) float32 unit
    descriptors. Other shapes are a ValueError: the network's pooling would take any patch of
    17 px or more and return descriptors of another width. The model's train/eval mode is kept."""
    if tuple(patches.shape[1:]) != PATCH_SHAPE or len(patches.shape) != 4:
        raise ValueError(f"patches must be (N, {', '.join(map(str, PATCH_SHAPE))}), got "
                         f"{tuple(patches.shape)}")
    if not _is_float(patches.dtype):
        raise ValueError(f"patches must be float in [0, 1], got {patches.dtype}")
    if len(patches) == 0:
        return np.zeros((0, DESCRIPTOR_DIM), np.float32)
    if batch_size is None:
        batch_size = CPU_BATCH if torch.device(device).type == "cpu" else GPU_BATCH
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    was_training = model.training
    model.eval()
    out = []
    try:
        for start in range(0, len(patches), batch_size):
            batch = torch.as_tensor(np.ascontiguousarray(patches[start:start + batch_size])
                                    if isinstance(patches, np.ndarray)
                                    else patches[start:start + batch_size])
            batch = batch.to(device, torch.float32)
            if batch.device.type == "cpu":   # oneDNN's convolutions are faster in this layout
                batch = batch.contiguous(memory_format=torch.channels_last)
            out.append(model(batch).float().cpu())
    finally:
        model.train(was_training)
    return torch.cat(out).numpy()


def _is_float(dtype) -> bool:
    """numpy's or torch's floating dtypes."""
    if isinstance(dtype, torch.dtype):
        return dtype.is_floating_point
    return np.issubdtype(dtype, np.floating)

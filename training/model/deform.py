"""Modulated deformable convolution (DCNv2, Zhu et al. 2019) written with `F.grid_sample`.

Why grid_sample: it exports to the plain ONNX GridSample op, which every onnxruntime CPU build
runs, whereas the ONNX DeformConv op needs onnxruntime >= 1.25 (onnx-quantization-notes.md).
Used for the spatial half of the radar-input attention, a 2 -> 1 channel conv, so its cost is small.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def modulated_deform_conv2d(
    x: Tensor, offset: Tensor, mask: Tensor, weight: Tensor, bias: Tensor | None, dilation: int = 1
) -> Tensor:
    """Stride-1, 'same'-padded modulated deformable convolution.

    x (B, C, H, W); weight (O, C, k, k); offset (B, 2k^2, H, W) holding (dy, dx) per kernel tap,
    taps in row-major order; mask (B, k^2, H, W), the modulation in [0, 1]. Tap t of output pixel
    (y, x) reads x bilinearly at (y + (t // k) * dilation - pad + dy, x + (t % k) * dilation - pad + dx),
    with zeros outside the map, weighted by the mask: out = bias + sum_t,c w[o, c, t] * m * x(p).
    """
    batch, channels, height, width = x.shape
    if height < 2 or width < 2:
        raise ValueError(f"deformable conv needs a map of at least 2x2, got {height}x{width}")
    kernel = weight.shape[-1]
    taps = kernel * kernel
    pad = dilation * (kernel - 1) // 2
    steps = torch.arange(kernel, device=x.device, dtype=x.dtype) * dilation - pad
    # align_corners=True maps -1 / +1 to the centres of the first / last pixel.
    scale_x, scale_y = 2.0 / (width - 1), 2.0 / (height - 1)
    cols = torch.arange(width, device=x.device, dtype=x.dtype).view(1, 1, 1, width)
    rows = torch.arange(height, device=x.device, dtype=x.dtype).view(1, 1, height, 1)
    base_x = (cols + steps.repeat(kernel).view(1, taps, 1, 1)) * scale_x - 1.0  # (1, k^2, 1, W)
    base_y = (rows + steps.repeat_interleave(kernel).view(1, taps, 1, 1)) * scale_y - 1.0  # (1, k^2, H, 1)
    offset = offset.view(batch, taps, 2, height, width)
    grid = torch.stack(
        [torch.add(base_x, offset[:, :, 1], alpha=scale_x), torch.add(base_y, offset[:, :, 0], alpha=scale_y)], dim=-1
    )  # (B, k^2, H, W, 2) normalised (x, y)
    sampled = F.grid_sample(
        x, grid.view(batch, taps * height, width, 2), mode="bilinear", padding_mode="zeros", align_corners=True
    )  # (B, C, k^2 * H, W)
    sampled = sampled.view(batch, channels, taps, height, width) * mask.unsqueeze(1)
    columns = sampled.reshape(batch, channels * taps, height * width)
    kernel_rows = weight.reshape(1, weight.shape[0], channels * taps).expand(batch, -1, -1)
    out = torch.bmm(kernel_rows, columns) if bias is None else torch.baddbmm(bias.view(1, -1, 1), kernel_rows, columns)
    return out.view(batch, weight.shape[0], height, width)


class ModulatedDeformConv2d(nn.Module):
    """DCNv2 layer: a regular conv predicts the offsets and masks from the input.

    Offsets and masks start at zero (mask 0.5), as in DCNv2, so training starts from a plain conv.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, dilation: int = 1) -> None:
        super().__init__()
        self.dilation = dilation
        taps = kernel_size * kernel_size
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.zeros(out_channels))
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        padding = dilation * (kernel_size - 1) // 2
        self.offset_mask = nn.Conv2d(in_channels, 3 * taps, kernel_size, padding=padding, dilation=dilation)
        nn.init.zeros_(self.offset_mask.weight)
        nn.init.zeros_(self.offset_mask.bias)
        self.taps = taps

    def forward(self, x: Tensor) -> Tensor:
        offset, mask = self.offset_mask(x).split([2 * self.taps, self.taps], dim=1)
        return modulated_deform_conv2d(x, offset, torch.sigmoid(mask), self.weight, self.bias, self.dilation)


class DeformableSpatialAttention(nn.Module):
    """Spatial attention on the radar map: [channel mean, channel max] -> deformable conv -> sigmoid.

    A deformable kernel follows the irregular, sparse shape of radar returns (paper, feature
    preparation) so clutter away from objects can be gated down.
    """

    def __init__(self, kernel_size: int = 3) -> None:
        super().__init__()
        self.conv = ModulatedDeformConv2d(2, 1, kernel_size)

    def forward(self, x: Tensor) -> Tensor:
        summary = torch.cat([x.mean(dim=1, keepdim=True), x.amax(dim=1, keepdim=True)], dim=1)
        return x * torch.sigmoid(self.conv(summary))

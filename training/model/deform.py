"""Modulated deformable convolution (DCNv2, Zhu et al. 2019) written with `F.grid_sample`.

In PyTorch the sampling is `F.grid_sample` (differentiable, any device). An ONNX export writes the
layer as `onnx_op` says: "DeformConv", the standard op (opset 19; onnxruntime's CPU provider from
1.25, the floor pyproject.toml sets), one kernel that at the 320x320 radar input ran in less than
half the time of the GridSample graph; or "GridSample", the same maths in plain ops that every
onnxruntime (and TensorRT) runs. Used for the spatial half of the radar-input attention, a 2 -> 1
channel conv.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from training.model.config import ONNX_DEFORM_OPS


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
    out_channels, kernel = weight.shape[0], weight.shape[-1]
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
    # Bilinear sampling is linear, so sum_c w[o, c, t] x_c(p) = (sum_c w[o, c, t] x_c)(p): each tap samples
    # one map per output channel instead of every input channel (half the samples for 2 -> 1).
    per_tap = torch.einsum("oct,bchw->bothw", weight.reshape(out_channels, channels, taps), x)
    maps = batch * out_channels * taps
    sampled = F.grid_sample(
        per_tap.reshape(maps, 1, height, width),
        grid.unsqueeze(1).expand(-1, out_channels, -1, -1, -1, -1).reshape(maps, height, width, 2),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=True,
    ).view(batch, out_channels, taps, height, width)
    out = (sampled * mask.unsqueeze(1)).sum(dim=2)
    return out if bias is None else out + bias.view(1, -1, 1, 1)


def onnx_deform_conv(x: Tensor, offset: Tensor, mask: Tensor, weight: Tensor, bias: Tensor, dilation: int) -> Tensor:
    """`modulated_deform_conv2d` as one ONNX DeformConv node (only inside `torch.onnx.export`): its
    offsets are (dy, dx) per tap in row-major tap order and its mask one value per tap, as here."""
    kernel = weight.shape[-1]
    pad = dilation * (kernel - 1) // 2
    return torch.onnx.ops.symbolic(
        "DeformConv",
        (x, weight, offset, bias, mask),
        {"kernel_shape": [kernel, kernel], "pads": [pad] * 4, "dilations": [dilation] * 2, "strides": [1, 1]},
        dtype=x.dtype,
        shape=(x.shape[0], weight.shape[0], x.shape[2], x.shape[3]),
        version=19,
    )


class ModulatedDeformConv2d(nn.Module):
    """DCNv2 layer: a regular conv predicts the offsets and masks from the input.

    Offsets and masks start at zero (mask 0.5), as in DCNv2, so training starts from a plain conv.
    `onnx_op` (one of ONNX_DEFORM_OPS) chooses the graph an ONNX export writes.
    """

    onnx_op: str = ONNX_DEFORM_OPS[0]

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
        exporting_node = torch.onnx.is_in_onnx_export() and self.onnx_op == "DeformConv"  # not a tensor value
        deform_conv = onnx_deform_conv if exporting_node else modulated_deform_conv2d
        return deform_conv(x, offset, torch.sigmoid(mask), self.weight, self.bias, self.dilation)


@contextlib.contextmanager
def onnx_op_of(network: nn.Module, onnx_op: str) -> Iterator[None]:
    """Every deformable layer of ``network`` exports as ``onnx_op`` inside the block; each gets its
    own choice back after it, so an export leaves the caller's network as it was."""
    layers = [layer for layer in network.modules() if isinstance(layer, ModulatedDeformConv2d)]
    chosen_before = [layer.onnx_op for layer in layers]
    for layer in layers:
        layer.onnx_op = onnx_op
    try:
        yield
    finally:
        for layer, chosen in zip(layers, chosen_before):
            layer.onnx_op = chosen


class DeformableSpatialAttention(nn.Module):
    """Spatial attention on the radar map: [channel mean, channel max] -> deformable conv -> sigmoid.

    A deformable kernel follows the irregular, sparse shape of radar returns (paper, feature
    preparation) so clutter away from objects can be gated down.

    ``stride`` 1 is the paper's: the attention at input resolution. A stride s > 1 (a speed option,
    same parameters) summarises s x s cells (mean of the channel means, max of the channel maxima,
    so a sparse return survives), runs the deformable conv on that s^2-times smaller map and
    upsamples the attention bilinearly to the input.
    """

    def __init__(self, kernel_size: int = 3, stride: int = 1) -> None:
        super().__init__()
        self.stride = stride
        self.conv = ModulatedDeformConv2d(2, 1, kernel_size)

    def forward(self, x: Tensor) -> Tensor:
        s = self.stride
        means, maxima = (x, x) if s == 1 else (F.avg_pool2d(x, s), F.max_pool2d(x, s))
        summary = torch.cat([means.mean(dim=1, keepdim=True), maxima.amax(dim=1, keepdim=True)], dim=1)
        attention = torch.sigmoid(self.conv(summary))
        if s > 1:
            attention = F.interpolate(attention, scale_factor=float(s), mode="bilinear", align_corners=False)
        return x * attention

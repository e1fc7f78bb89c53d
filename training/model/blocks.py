"""Small reusable layers: conv-BN-activation, depthwise-separable conv, channel shuffle, ECA and
shuffle attention. Everything here is per sample at inference (no statistics across the batch
outside BatchNorm's running averages) and exports to plain ONNX ops."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class Pointwise(nn.Conv2d):
    """A 1x1 convolution computed as one matmul over the flattened map.

    Same weights, maths and state dict as nn.Conv2d(kernel_size=1); why: oneDNN's NCHW 1x1 conv is
    up to 10x slower than a GEMM for few input channels (16 -> 128 at 80x80: 2.5 ms vs 0.3 ms on
    our 2-core CPU), and CoC blocks are mostly such convs. Exports as ONNX MatMul + Add.
    """

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True) -> None:
        super().__init__(in_channels, out_channels, 1, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        batch, channels, height, width = x.shape
        # An explicit bmm: torch.matmul would fold (O, C) @ (B, C, N) into a transposed mm plus a copy.
        weight = self.weight.view(1, self.out_channels, channels).expand(batch, -1, -1)
        points = x.reshape(batch, channels, height * width)
        if self.bias is None:
            out = torch.bmm(weight, points)
        else:
            out = torch.baddbmm(self.bias.view(1, self.out_channels, 1), weight, points)
        return out.view(batch, self.out_channels, height, width)


class ConvBnAct(nn.Sequential):
    """Conv (no bias) -> BatchNorm -> activation; `activation=None` leaves it affine."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 1,
        stride: int = 1,
        dilation: int = 1,
        groups: int = 1,
        activation: type[nn.Module] | None = nn.SiLU,
    ) -> None:
        padding = dilation * (kernel_size - 1) // 2
        pointwise = kernel_size == 1 and stride == 1 and groups == 1
        super().__init__(
            Pointwise(in_channels, out_channels, bias=False)
            if pointwise
            else nn.Conv2d(in_channels, out_channels, kernel_size, stride, padding, dilation, groups, bias=False),
            nn.BatchNorm2d(out_channels),
            activation() if activation is not None else nn.Identity(),
        )


class DepthwiseSeparableConv(nn.Sequential):
    """3x3 depthwise + 1x1 pointwise, each with BN + SiLU: the YOLOX-nano head convolution."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3) -> None:
        super().__init__(
            ConvBnAct(in_channels, in_channels, kernel_size, groups=in_channels),
            ConvBnAct(in_channels, out_channels, 1),
        )


def channel_shuffle_order(channels: int, groups: int) -> list[int]:
    """Source channel of every output channel of a ShuffleNet channel shuffle.

    For `channels` divisible by `groups` this is exactly reshape(groups, channels // groups) ->
    transpose -> flatten; otherwise the same interleave with a shorter last group, so that
    unequal halves (IRC at the input: 3 image + 4 radar channels) are mixed too.
    """
    per_group = math.ceil(channels / groups)
    return sorted(range(channels), key=lambda channel: (channel % per_group, channel // per_group))


class ChannelShuffle(nn.Module):
    """Interleave channel groups (ShuffleNet), as a constant gather that exports as ONNX Gather."""

    order: Tensor

    def __init__(self, channels: int, groups: int) -> None:
        super().__init__()
        self.register_buffer("order", torch.tensor(channel_shuffle_order(channels, groups)), persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        return x.index_select(1, self.order)


def eca_kernel_size(channels: int, gamma: float = 2.0, b: float = 1.0) -> int:
    """ECA's adaptive kernel: odd(|log2(C) + b| / gamma)."""
    size = int(abs((math.log2(channels) + b) / gamma))
    return size if size % 2 else size + 1


class ECA(nn.Module):
    """Efficient Channel Attention (Wang et al. 2020): a 1-D conv across the globally pooled
    channels gives one sigmoid gate per channel, without dimensionality reduction."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        kernel_size = eca_kernel_size(channels)
        self.conv = nn.Conv1d(1, 1, kernel_size, padding=kernel_size // 2, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        pooled = x.mean(dim=(2, 3)).unsqueeze(1)  # (B, 1, C)
        gate = torch.sigmoid(self.conv(pooled)).transpose(1, 2).unsqueeze(-1)  # (B, C, 1, 1)
        return x * gate


class ShuffleAttention(nn.Module):
    """Shuffle attention (Zhang et al. 2021), the first step of IRC (paper eqs. 4 and 5).

    Channels are cut into `groups` segments; in each, one part gets channel attention
    sigma(W_c * GP(x) + b_c) * x (eq. 4) and the other spatial attention
    sigma(W_s * GN(x) + b_s) * x (eq. 5); the parts are concatenated and channel-shuffled.
    `groups` is reduced to gcd(channels, groups) so any width works (3 channels at the input).
    """

    def __init__(self, channels: int, groups: int) -> None:
        super().__init__()
        self.groups = math.gcd(channels, groups)
        per_group = channels // self.groups
        if per_group < 2:
            raise ValueError(f"shuffle attention needs at least 2 channels per group, got {channels} channels")
        self.channel_part = per_group // 2
        self.spatial_part = per_group - self.channel_part
        self.channel_weight = nn.Parameter(torch.zeros(1, self.channel_part, 1, 1))
        self.channel_bias = nn.Parameter(torch.ones(1, self.channel_part, 1, 1))
        self.spatial_weight = nn.Parameter(torch.zeros(1, self.spatial_part, 1, 1))
        self.spatial_bias = nn.Parameter(torch.ones(1, self.spatial_part, 1, 1))
        # No affine of its own: W_s and b_s of eq. 5 already scale and shift GN(x) (an affine GN
        # would be redundant and, with W_s starting at 0, would get no gradient).
        self.group_norm = nn.GroupNorm(self.spatial_part, self.spatial_part, affine=False)
        self.shuffle = ChannelShuffle(channels, 2)

    def forward(self, x: Tensor) -> Tensor:
        batch, channels, height, width = x.shape
        segments = x.reshape(batch * self.groups, channels // self.groups, height, width)
        channel_in, spatial_in = segments.split([self.channel_part, self.spatial_part], dim=1)
        channel_gate = torch.sigmoid(
            self.channel_weight * channel_in.mean(dim=(2, 3), keepdim=True) + self.channel_bias
        )
        spatial_gate = torch.sigmoid(self.spatial_weight * self.group_norm(spatial_in) + self.spatial_bias)
        attended = torch.cat([channel_in * channel_gate, spatial_in * spatial_gate], dim=1)
        return self.shuffle(attended.reshape(batch, channels, height, width))

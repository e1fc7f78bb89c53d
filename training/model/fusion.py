"""Asymmetric Fair Fusion (AFF): RIM enhances the image from the radar (for segmentation), IRC the
radar from the image (for detection). One AFF pair at the input and after every VRCoC stage."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from training.model.blocks import ChannelShuffle, ConvBnAct, ShuffleAttention


def per_sample_min_max(x: Tensor, eps: float = 1e-6) -> Tensor:
    """Scale each sample to [0, 1] by its own min and max over (C, H, W).

    The released code took the min-max over the whole batch, so a frame's output depended on the
    other frames of the batch; per sample, inference alone and in a batch agree.
    """
    low = x.amin(dim=(1, 2, 3), keepdim=True)
    high = x.amax(dim=(1, 2, 3), keepdim=True)
    return (x - low) / (high - low + eps)


class RIM(nn.Module):
    """Radar-Image Multiplication, paper eq. 9 (from brightness/contrast, eq. 8):
    n = Norm(W_r f^R + b_r); f^I' = (1 + n) * f^I + gamma * n.

    W_r is a 3x3 conv + BN + ReLU (released code); Norm is the per-sample min-max; gamma is a
    learned scalar, starting at 0 so the brightness term is learned from a contrast-only start.
    """

    def __init__(self, image_channels: int, radar_channels: int) -> None:
        super().__init__()
        self.project = ConvBnAct(radar_channels, image_channels, 3, activation=nn.ReLU)
        self.gamma = nn.Parameter(torch.zeros(1))

    def forward(self, image: Tensor, radar: Tensor) -> Tensor:
        radar_mask = per_sample_min_max(self.project(radar))
        return (1.0 + radar_mask) * image + self.gamma * radar_mask


class IRC(nn.Module):
    """Image-Radar Concatenation, paper eqs. 4-7 (shuffle attention eqs. 4-5, concatenation eq. 6, eq. 7):
    f^IR = S([SA(f^I), f^R]); f^R' = W_f f^IR + b_f + f^R (long residual).

    W_f is a 1x1 conv + BN, affine as in eq. 7 (BN folds into W_f, b_f at inference).
    """

    def __init__(self, image_channels: int, radar_channels: int, groups: int) -> None:
        super().__init__()
        self.attention = ShuffleAttention(image_channels, groups)
        self.shuffle = ChannelShuffle(image_channels + radar_channels, 2)
        self.feed_forward = ConvBnAct(image_channels + radar_channels, radar_channels, 1, activation=None)

    def forward(self, image: Tensor, radar: Tensor) -> Tensor:
        joint = self.shuffle(torch.cat([self.attention(image), radar], dim=1))
        return self.feed_forward(joint) + radar


class AFF(nn.Module):
    """RIM then IRC (the released order): the image is updated from the radar, then the radar from
    the updated image. Either can be switched off for the paper's ablations."""

    def __init__(self, image_channels: int, radar_channels: int, groups: int, use_rim: bool, use_irc: bool) -> None:
        super().__init__()
        self.rim = RIM(image_channels, radar_channels) if use_rim else None
        self.irc = IRC(image_channels, radar_channels, groups) if use_irc else None

    def forward(self, image: Tensor, radar: Tensor) -> tuple[Tensor, Tensor]:
        if self.rim is not None:
            image = self.rim(image, radar)
        if self.irc is not None:
            radar = self.irc(image, radar)
        return image, radar


class ConcatFusion(nn.Module):
    """Ablation "plain concatenation instead of AFF": both branches receive a 1x1 conv of [f^I, f^R]
    as a residual, the same symmetric, shared fusion for both tasks."""

    def __init__(self, image_channels: int, radar_channels: int) -> None:
        super().__init__()
        joint = image_channels + radar_channels
        self.to_image = ConvBnAct(joint, image_channels, 1, activation=None)
        self.to_radar = ConvBnAct(joint, radar_channels, 1, activation=None)

    def forward(self, image: Tensor, radar: Tensor) -> tuple[Tensor, Tensor]:
        joint = torch.cat([image, radar], dim=1)
        return image + self.to_image(joint), radar + self.to_radar(joint)

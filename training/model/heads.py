"""Prediction heads: YOLOX detection head (decoupled, or coupled for the ablation) and the
segmentation head.

Detection output per level, shape (B, 5 + nc, H/s, W/s), channels
[dx, dy, log w, log h (stride units, YOLOX convention), obj logit, nc class logits], raw
(training/decode.py decodes them). The head convolutions are depthwise-separable as in
YOLOX-nano, which is what gives the released head its 0.08 M parameters at nano width.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from training.model.blocks import ConvBnAct, DepthwiseSeparableConv
from training.model.config import DetectionHeadKind

PRIOR_LOGIT = -math.log((1.0 - 0.01) / 0.01)  # YOLOX: objectness and classes start at probability 0.01


def prior_bias(conv: nn.Conv2d) -> nn.Conv2d:
    nn.init.constant_(conv.bias, PRIOR_LOGIT)
    return conv


class DecoupledLevel(nn.Module):
    """1x1 stem, then a classification branch and a regression branch (with objectness)."""

    def __init__(self, in_channels: int, hidden: int, num_classes: int) -> None:
        super().__init__()
        self.stem = ConvBnAct(in_channels, hidden, 1)
        self.cls_convs = nn.Sequential(DepthwiseSeparableConv(hidden, hidden), DepthwiseSeparableConv(hidden, hidden))
        self.reg_convs = nn.Sequential(DepthwiseSeparableConv(hidden, hidden), DepthwiseSeparableConv(hidden, hidden))
        self.cls_pred = prior_bias(nn.Conv2d(hidden, num_classes, 1))
        self.reg_pred = nn.Conv2d(hidden, 4, 1)
        self.obj_pred = prior_bias(nn.Conv2d(hidden, 1, 1))

    def forward(self, x: Tensor) -> Tensor:
        x = self.stem(x)
        regression = self.reg_convs(x)
        return torch.cat(
            [self.reg_pred(regression), self.obj_pred(regression), self.cls_pred(self.cls_convs(x))], dim=1
        )


class CoupledLevel(nn.Module):
    """Ablation: one shared branch predicting all 5 + nc channels."""

    def __init__(self, in_channels: int, hidden: int, num_classes: int) -> None:
        super().__init__()
        self.stem = ConvBnAct(in_channels, hidden, 1)
        self.convs = nn.Sequential(DepthwiseSeparableConv(hidden, hidden), DepthwiseSeparableConv(hidden, hidden))
        self.pred = nn.Conv2d(hidden, 5 + num_classes, 1)
        with torch.no_grad():
            self.pred.bias[4:].fill_(PRIOR_LOGIT)  # objectness and classes; regression stays 0

    def forward(self, x: Tensor) -> Tensor:
        return self.pred(self.convs(self.stem(x)))


class DetectionHead(nn.Module):
    """One YOLOX head level per pyramid level (strides 8, 16, 32); weights are not shared."""

    def __init__(self, in_channels: tuple[int, ...], hidden: int, num_classes: int, kind: DetectionHeadKind) -> None:
        super().__init__()
        level = DecoupledLevel if kind is DetectionHeadKind.DECOUPLED else CoupledLevel
        self.levels = nn.ModuleList(level(channels, hidden, num_classes) for channels in in_channels)

    def forward(self, pyramid: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
        return tuple(level(x) for level, x in zip(self.levels, pyramid))


class SegmentationHead(nn.Module):
    """A 1x1 conv to the classes on the stride-4 feature, bilinear x4 to input resolution.

    The logits are plain (the released code passed them through BN + ReLU, so they could never be
    negative and a class could never be ruled out)."""

    def __init__(self, in_channels: int, num_classes: int, scale: int = 4) -> None:
        super().__init__()
        self.scale = scale
        self.classify = nn.Conv2d(in_channels, num_classes, 1)

    def forward(self, x: Tensor) -> Tensor:
        logits = self.classify(x)
        return F.interpolate(logits, scale_factor=float(self.scale), mode="bilinear", align_corners=False)

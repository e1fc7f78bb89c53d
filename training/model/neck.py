"""VRCoC-FPN: the dual feature pyramid (paper, section Dual Feature Pyramid Networks).

Vision branch (segmentation): ASPP on the image stage-4 features, then top-down to stride 4; each
level up-samples, concatenates the image skip, channel-shuffles, applies shuffle attention, and
runs a CoC unit. Radar branch (detection): a CoC unit on the radar stage-4 features (P5), then
top-down to P4 and P3; each level concatenates the radar skip and, with neck fusion, the vision
branch's feature of the same stride ("each stage integrates feature maps from the corresponding
stage in the vision branch"). Every level's region grid matches the backbone's (regions of
H/32 x W/32 points), so clustering is valid for every supported input size.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from training.model.blocks import ChannelShuffle, ConvBnAct, ShuffleAttention
from training.model.coc import ContextClusterStage
from training.model.config import ModelConfig, NeckUnit


class ASPP(nn.Module):
    """Atrous Spatial Pyramid Pooling (DeepLab v3+): 1x1, three dilated 3x3 (6, 12, 18) and a global
    pool branch, concatenated and projected. The pool branch has no BN so batch-1 training works."""

    def __init__(self, in_channels: int, out_channels: int, dilations: tuple[int, ...] = (6, 12, 18)) -> None:
        super().__init__()
        self.branches = nn.ModuleList(
            [
                ConvBnAct(in_channels, out_channels, 1),
                *(ConvBnAct(in_channels, out_channels, 3, dilation=d) for d in dilations),
            ]
        )
        self.pool = nn.Sequential(nn.Conv2d(in_channels, out_channels, 1), nn.SiLU())
        self.project = ConvBnAct(out_channels * (len(dilations) + 2), out_channels, 1)

    def forward(self, x: Tensor) -> Tensor:
        _, _, height, width = x.shape
        pooled = self.pool(x.mean(dim=(2, 3), keepdim=True)).expand(-1, -1, height, width)
        return self.project(torch.cat([*(branch(x) for branch in self.branches), pooled], dim=1))


class ConvUnit(nn.Module):
    """Ablation unit for Conv-FPN: x + two 3x3 conv-BN-SiLU."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.convs = nn.Sequential(ConvBnAct(dim, dim, 3), ConvBnAct(dim, dim, 3))

    def forward(self, x: Tensor) -> Tensor:
        return x + self.convs(x)


def make_unit(config: ModelConfig, stage: int, dim: int) -> nn.Module:
    """The FPN unit at the stride of backbone stage `stage` (0 = stride 4)."""
    if config.neck_unit is NeckUnit.CONV:
        return ConvUnit(dim)
    return ContextClusterStage(
        dim,
        1,
        config.heads[stage],
        config.head_dim,
        config.folds[stage],
        config.proposals,
        config.neck_mlp_ratio,
        config.layer_scale,
        config.mlp_activation,
    )


def upsample2(x: Tensor) -> Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="nearest")


class SegmentationLevel(nn.Module):
    """One top-down level of the vision branch: [up(x), skip] -> shuffle -> SA -> 1x1 -> unit."""

    def __init__(self, config: ModelConfig, stage: int, in_channels: int, skip_channels: int) -> None:
        super().__init__()
        joint = in_channels + skip_channels
        dim = config.dims[stage]
        self.mix = nn.Sequential(
            ChannelShuffle(joint, 2), ShuffleAttention(joint, config.neck_shuffle_groups), ConvBnAct(joint, dim, 1)
        )
        self.unit = make_unit(config, stage, dim)

    def forward(self, x: Tensor, skip: Tensor) -> Tensor:
        return self.unit(self.mix(torch.cat([upsample2(x), skip], dim=1)))


class DetectionLevel(nn.Module):
    """One top-down level of the radar branch: [up(x), radar skip, (vision feature)] -> 1x1 -> unit."""

    def __init__(
        self, config: ModelConfig, stage: int, in_channels: int, skip_channels: int, vision_channels: int
    ) -> None:
        super().__init__()
        dim = config.dims[stage]
        self.merge = ConvBnAct(in_channels + skip_channels + vision_channels, dim, 1)
        self.unit = make_unit(config, stage, dim)

    def forward(self, x: Tensor, skips: list[Tensor]) -> Tensor:
        return self.unit(self.merge(torch.cat([upsample2(x), *skips], dim=1)))


class VRCoCFPN(nn.Module):
    """Returns the stride-4 segmentation feature and the detection pyramid (P3, P4, P5)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        dims = config.dims
        self.neck_fusion = config.neck_fusion
        self.aspp = ASPP(dims[3], config.aspp_dim)
        self.segmentation_levels = nn.ModuleList(
            [
                SegmentationLevel(config, 2, config.aspp_dim, dims[2]),
                SegmentationLevel(config, 1, dims[2], dims[1]),
                SegmentationLevel(config, 0, dims[1], dims[0]),
            ]
        )
        self.top = make_unit(config, 3, dims[3])
        self.detection_levels = nn.ModuleList(
            [
                DetectionLevel(config, stage, dims[stage + 1], dims[stage], dims[stage] if config.neck_fusion else 0)
                for stage in (2, 1)
            ]
        )

    def forward(
        self, image: tuple[Tensor, ...], radar: tuple[Tensor, ...]
    ) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor]]:
        vision = [self.aspp(image[3])]
        for level, skip in zip(self.segmentation_levels, (image[2], image[1], image[0])):
            vision.append(level(vision[-1], skip))
        # vision: strides 32, 16, 8, 4
        p5 = self.top(radar[3])
        pyramid = [p5]
        for level, stage, vision_feature in zip(self.detection_levels, (2, 1), (vision[1], vision[2])):
            skips = [radar[stage], vision_feature] if self.neck_fusion else [radar[stage]]
            pyramid.append(level(pyramid[-1], skips))
        p5, p4, p3 = pyramid
        return vision[3], (p3, p4, p5)

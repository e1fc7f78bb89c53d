"""VRCoC: the dual-branch Contextual Clustering backbone (paper, section VRCoC).

Image points are RGB + 2 position channels, radar points REVP + 2 position channels. Each branch
has four stages of Point Reducer + CoC blocks ([2, 2, 6, 2]); an AFF pair (fusion.py) joins the
branches at the input and after every stage.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from training.model.blocks import ECA, Pointwise
from training.model.coc import ContextClusterStage, PointReducer
from training.model.config import FusionKind, ModelConfig
from training.model.deform import DeformableSpatialAttention
from training.model.fusion import AFF, ConcatFusion

POSITION_CHANNELS = 2


def position_channels(x: Tensor) -> Tensor:
    """(B, 2, H, W): [i / w - 0.5, j / h - 0.5] for the pixel in column i, row j (paper, feature
    preparation), computed from x's own shape so that every input size works."""
    batch, _, height, width = x.shape
    xs = torch.arange(width, device=x.device, dtype=x.dtype) / width - 0.5
    ys = torch.arange(height, device=x.device, dtype=x.dtype) / height - 0.5
    grid = torch.stack([xs.view(1, width).expand(height, width), ys.view(height, 1).expand(height, width)])
    return grid.unsqueeze(0).expand(batch, -1, -1, -1)


class RadarInputAttention(nn.Sequential):
    """Channel attention (ECA) then spatial attention (deformable conv) on the REVP map, before the
    first Point Reducer: weights down multipath and surface clutter (paper, feature preparation)."""

    def __init__(self, channels: int, stride: int = 1) -> None:
        super().__init__(ECA(channels), DeformableSpatialAttention(stride=stride))


class VRCoCBranch(nn.Module):
    """One branch: per stage a Point Reducer (4x4 stride 4, then 3x3 stride 2) and its CoC blocks."""

    def __init__(self, in_channels: int, config: ModelConfig) -> None:
        super().__init__()
        dims = config.dims
        inputs = (in_channels, *dims[:-1])
        self.reducers = nn.ModuleList(
            PointReducer(inputs[i], dims[i], 4, 4, 0) if i == 0 else PointReducer(inputs[i], dims[i], 3, 2, 1)
            for i in range(4)
        )
        self.stages = nn.ModuleList(
            ContextClusterStage(
                dims[i],
                config.depths[i],
                config.heads[i],
                config.head_dim,
                config.folds[i],
                config.proposals,
                config.mlp_ratios[i],
                config.layer_scale,
                config.mlp_activation,
            )
            for i in range(4)
        )

    def stage(self, index: int, x: Tensor) -> Tensor:
        return self.stages[index](self.reducers[index](x))


class BackboneFeatures(NamedTuple):
    """Fused stage outputs at strides 4, 8, 16, 32 of each branch. Camera-only: radar is image."""

    image: tuple[Tensor, ...]
    radar: tuple[Tensor, ...]


def make_fusion(config: ModelConfig, image_channels: int, radar_channels: int) -> nn.Module:
    if config.fusion is FusionKind.CONCAT:
        return ConcatFusion(image_channels, radar_channels)
    return AFF(image_channels, radar_channels, config.shuffle_groups, config.use_rim, config.use_irc)


class VRCoC(nn.Module):
    """The backbone: stems, radar-input attention, both branches and the five fusion points."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.image_stem = Pointwise(config.image_channels, config.image_channels)
        self.image_branch = VRCoCBranch(config.image_channels + POSITION_CHANNELS, config)
        self.radar_stem: nn.Module | None = None
        self.radar_attention: nn.Module | None = None
        self.radar_branch: VRCoCBranch | None = None
        self.fusion = nn.ModuleList()
        if config.uses_radar:
            self.radar_stem = Pointwise(config.radar_channels, config.radar_channels)
            if config.radar_attention:
                self.radar_attention = RadarInputAttention(config.radar_channels, config.radar_attention_stride)
            self.radar_branch = VRCoCBranch(config.radar_channels + POSITION_CHANNELS, config)
            pairs = [(config.image_channels, config.radar_channels), *((d, d) for d in config.dims)]
            self.fusion.extend(
                make_fusion(config, image_channels, radar_channels) for image_channels, radar_channels in pairs
            )

    def forward(self, image: Tensor, radar: Tensor | None) -> BackboneFeatures:
        image = self.image_stem(image)
        if self.radar_branch is None:
            image = torch.cat([image, position_channels(image)], dim=1)
            features = []
            for index in range(4):
                image = self.image_branch.stage(index, image)
                features.append(image)
            return BackboneFeatures(tuple(features), tuple(features))
        assert radar is not None and self.radar_stem is not None
        radar = self.radar_stem(radar)
        if self.radar_attention is not None:
            radar = self.radar_attention(radar)
        image, radar = self.fusion[0](image, radar)
        image = torch.cat([image, position_channels(image)], dim=1)
        radar = torch.cat([radar, position_channels(radar)], dim=1)
        image_features, radar_features = [], []
        for index in range(4):
            image = self.image_branch.stage(index, image)
            radar = self.radar_branch.stage(index, radar)
            image, radar = self.fusion[index + 1](image, radar)
            image_features.append(image)
            radar_features.append(radar)
        return BackboneFeatures(tuple(image_features), tuple(radar_features))

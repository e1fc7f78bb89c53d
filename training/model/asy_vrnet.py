"""ASY-VRNet: VRCoC backbone with AFF fusion, VRCoC-FPN neck, YOLOX detection and segmentation heads."""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

from training.model.backbone import VRCoC
from training.model.config import ModelConfig, model_config
from training.model.heads import DetectionHead, SegmentationHead
from training.model.neck import VRCoCFPN

INPUT_MULTIPLE = 32  # the coarsest stride; CoC regions are H/32 x W/32 points at every level


class AsyVrnetOutput(NamedTuple):
    """Raw model outputs. A NamedTuple flattens to four ONNX outputs in this order."""

    detection: tuple[Tensor, Tensor, Tensor]  # strides 8, 16, 32: (B, 5 + nc, H/s, W/s)
    segmentation: Tensor  # (B, num_seg_classes, H, W) logits


class AsyVrnet(nn.Module):
    """`model(image, radar)`: image (B, 3, H, W) and REVP radar map (B, 4, H, W), normalised by the
    caller, sides multiples of 32. Camera-only models ignore `radar` (it may be None)."""

    strides: tuple[int, int, int] = (8, 16, 32)

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.num_classes = config.num_classes
        self.num_seg_classes = config.num_seg_classes
        self.backbone = VRCoC(config)
        self.neck = VRCoCFPN(config)
        self.detection_head = DetectionHead(
            config.dims[1:], config.detection_head_dim, config.num_classes, config.detection_head
        )
        self.segmentation_head = SegmentationHead(config.dims[0], config.num_seg_classes)

    def forward(self, image: Tensor, radar: Tensor | None = None) -> AsyVrnetOutput:
        self.check_inputs(image, radar)
        features = self.backbone(image, radar)
        segmentation_feature, pyramid = self.neck(features.image, features.radar)
        detection = self.detection_head(pyramid)
        return AsyVrnetOutput(detection=detection, segmentation=self.segmentation_head(segmentation_feature))

    def check_inputs(self, image: Tensor, radar: Tensor | None) -> None:
        """Shape checks with messages that say what to pass instead (static shapes: export-safe)."""
        config = self.config
        if image.dim() != 4 or image.shape[1] != config.image_channels:
            raise ValueError(f"image: expected shape (B, {config.image_channels}, H, W), got {tuple(image.shape)}")
        height, width = image.shape[-2:]
        if height % INPUT_MULTIPLE or width % INPUT_MULTIPLE:
            raise ValueError(
                f"image: {height}x{width} is not a supported size; letterbox to sides that are multiples of "
                f"{INPUT_MULTIPLE} (e.g. 320x320 or 384x640)"
            )
        if not config.uses_radar:
            return
        if radar is None:
            raise ValueError(f"radar: this model fuses radar; pass the REVP map (B, {config.radar_channels}, H, W)")
        expected = (image.shape[0], config.radar_channels, height, width)
        if tuple(radar.shape) != expected:
            raise ValueError(f"radar: expected shape {expected} to match the image, got {tuple(radar.shape)}")


def build_model(
    name: str, num_classes: int = 7, num_seg_classes: int = 9, *, seed: int | None = None, **ablation_switches: Any
) -> AsyVrnet:
    """ASY-VRNet of a named size (`MODEL_NAMES`); `ablation_switches` are ModelConfig fields, e.g.
    use_rim=False, use_irc=False, neck_fusion=False, detection_head="coupled", radar_attention=False,
    neck_unit="conv", camera_only=True, fusion="concat" (config.ABLATIONS lists the paper's).

    The initial weights come from torch's global generator, or, with `seed`, from a private one
    (the same seed gives the same weights, and the global state is left untouched)."""
    config = model_config(name, num_classes, num_seg_classes, **ablation_switches)
    if seed is None:
        return AsyVrnet(config)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return AsyVrnet(config)

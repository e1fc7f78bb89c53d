"""Typed configuration of ASY-VRNet: the size table and the ablation switches.

Plain dataclasses and enums, no torch: the CLI validates names and switches before torch loads.
The widths and stage numbers are those of the authors' released model (docs/reference.md, "Structure"),
whose nano size (width 0.25, 320x320) is the paper's 4.12 M parameters / 3.26 GFLOPs.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from enum import StrEnum
from typing import Any


class FusionKind(StrEnum):
    """How the two backbone branches exchange features at the input and after every stage."""

    AFF = "aff"  # the paper: RIM (radar -> image) then IRC (image -> radar)
    CONCAT = "concat"  # ablation: plain concatenation + 1x1 conv, symmetric


class NeckUnit(StrEnum):
    """The unit that processes every level of the feature pyramid."""

    COC = "coc"  # the paper's VRCoC-FPN: a Contextual Clustering block per level
    CONV = "conv"  # ablation "CoC-FPN -> Conv-FPN": two 3x3 convolutions with a residual


class MlpActivation(StrEnum):
    """The activation inside every CoC block's MLP."""

    GELU = "gelu"  # the paper's (exact, erf)
    GELU_TANH = "gelu-tanh"  # GELU's tanh approximation
    QUICK_GELU = "quick-gelu"  # x * sigmoid(1.702 x): onnxruntime fuses it into one QuickGelu node


# Strides the radar attention may run at: divisors of the input multiple (32), 1 = the input resolution.
RADAR_ATTENTION_STRIDES = (1, 2, 4, 8)

# How an ONNX export writes a deformable convolution (deform.py); the first is the default.
ONNX_DEFORM_OPS = ("DeformConv", "GridSample")


class DetectionHeadKind(StrEnum):
    """YOLOX head variant."""

    DECOUPLED = "decoupled"  # the paper: separate classification and regression branches
    COUPLED = "coupled"  # ablation "-decouple detection head": one shared branch


WIDTHS: dict[str, float] = {
    "asy-vrnet-nano": 0.25,
    "asy-vrnet-tiny": 0.375,
    "asy-vrnet-s": 0.5,
    "asy-vrnet-m": 0.75,
    "asy-vrnet-l": 1.0,
}
MODEL_NAMES: tuple[str, ...] = tuple(WIDTHS)

# Paper ablations (its tables of ablations and fusion methods) as build_model keyword arguments.
ABLATIONS: dict[str, dict[str, Any]] = {
    "no-rim": {"use_rim": False},
    "no-irc": {"use_irc": False},
    "no-neck-fusion": {"neck_fusion": False},
    "coupled-head": {"detection_head": DetectionHeadKind.COUPLED},
    "no-radar-attention": {"radar_attention": False},
    "conv-fpn": {"neck_unit": NeckUnit.CONV},
    "camera-only": {"camera_only": True},
    "concat-fusion": {"fusion": FusionKind.CONCAT},
}


def round_channels(value: float, divisor: int = 8) -> int:
    """Round a scaled width to a multiple of `divisor` (at least `divisor`): shuffle attention
    splits channels into 2 x groups parts, so widths must stay divisible."""
    return max(divisor, int(value + divisor / 2) // divisor * divisor)


@dataclass(frozen=True)
class ModelConfig:
    """Everything that decides the architecture; `build_model` makes one from a name and switches."""

    name: str = "asy-vrnet-nano"
    width: float = 0.25
    num_classes: int = 7
    num_seg_classes: int = 9
    image_channels: int = 3
    radar_channels: int = 4
    # VRCoC backbone, per stage (widths before scaling).
    base_dims: tuple[int, int, int, int] = (64, 128, 320, 512)
    depths: tuple[int, int, int, int] = (2, 2, 6, 2)
    mlp_ratios: tuple[int, int, int, int] = (8, 8, 4, 4)
    heads: tuple[int, int, int, int] = (4, 4, 8, 8)
    head_dim: int = 32  # per clustering head; not scaled by width (as released)
    folds: tuple[int, int, int, int] = (8, 4, 2, 1)  # regions per side; every region is H/32 x W/32
    proposals: int = 2  # cluster centres per region side
    layer_scale: float = 1e-5
    neck_mlp_ratio: int = 2  # FPN CoC units refine fused features: a narrower MLP keeps nano at the paper's FLOPs
    shuffle_groups: int = 4  # shuffle attention in IRC
    neck_shuffle_groups: int = 8  # shuffle attention in the segmentation path of the neck
    base_aspp_dim: int = 512
    base_head_dim: int = 256  # YOLOX head hidden width before scaling
    # Ablation switches: the defaults are the paper's model.
    use_rim: bool = True
    use_irc: bool = True
    neck_fusion: bool = True
    radar_attention: bool = True
    fusion: FusionKind = FusionKind.AFF
    neck_unit: NeckUnit = NeckUnit.COC
    detection_head: DetectionHeadKind = DetectionHeadKind.DECOUPLED
    camera_only: bool = False
    # Speed options (docs/results.md); the defaults are the paper-faithful model (PAPER_FAITHFUL).
    radar_attention_stride: int = 1  # the deformable radar attention runs on the map pooled by this, 1 = input resolution
    mlp_activation: MlpActivation = MlpActivation.GELU

    def __post_init__(self) -> None:
        for field_name, enum in (
            ("fusion", FusionKind),
            ("neck_unit", NeckUnit),
            ("detection_head", DetectionHeadKind),
            ("mlp_activation", MlpActivation),
        ):
            value = getattr(self, field_name)
            try:
                object.__setattr__(self, field_name, enum(value))
            except ValueError:
                choices = ", ".join(member.value for member in enum)
                raise ValueError(f"ModelConfig.{field_name}={value!r}: choose one of {choices}") from None
        if self.radar_attention_stride not in RADAR_ATTENTION_STRIDES:
            raise ValueError(
                f"ModelConfig.radar_attention_stride={self.radar_attention_stride}: choose one of "
                f"{', '.join(map(str, RADAR_ATTENTION_STRIDES))} (1 = the paper's input resolution)"
            )
        if not self.width > 0:
            raise ValueError(f"ModelConfig.width={self.width}: must be > 0 (nano is 0.25)")
        for field_name in (
            "num_classes",
            "num_seg_classes",
            "image_channels",
            "radar_channels",
            "head_dim",
            "proposals",
        ):
            if getattr(self, field_name) < 1:
                raise ValueError(f"ModelConfig.{field_name}={getattr(self, field_name)}: must be >= 1")

    @property
    def dims(self) -> tuple[int, int, int, int]:
        """Channels of the four stages after the width multiplier (nano: 16, 32, 80, 128)."""
        return tuple(round_channels(base * self.width) for base in self.base_dims)  # type: ignore[return-value]

    @property
    def aspp_dim(self) -> int:
        return round_channels(self.base_aspp_dim * self.width)

    @property
    def detection_head_dim(self) -> int:
        return round_channels(self.base_head_dim * self.width)

    @property
    def uses_radar(self) -> bool:
        return not self.camera_only

    @property
    def paper_faithful(self) -> bool:
        """The speed options at the paper's choices (ablation switches aside)."""
        return all(getattr(self, name) == value for name, value in PAPER_FAITHFUL.items())


# The speed options as the paper has them: radar attention at input resolution, exact GELU.
PAPER_FAITHFUL: dict[str, Any] = {"radar_attention_stride": 1, "mlp_activation": MlpActivation.GELU}


def model_config(name: str, num_classes: int = 7, num_seg_classes: int = 9, **switches: Any) -> ModelConfig:
    """The config of a named size with any field overridden; unknown names and fields are errors."""
    if name not in WIDTHS:
        raise ValueError(f"unknown model name {name!r}: choose one of {', '.join(MODEL_NAMES)}")
    known = {f.name for f in dataclasses.fields(ModelConfig)} - set(SIZE_FIELDS)
    unknown = sorted(set(switches) - known)
    if unknown:
        raise TypeError(
            f"build_model got unknown option(s) {', '.join(unknown)}; valid options: {', '.join(sorted(known))}"
        )
    return ModelConfig(
        name=name, width=WIDTHS[name], num_classes=num_classes, num_seg_classes=num_seg_classes, **switches
    )


SIZE_FIELDS = ("name", "width", "num_classes", "num_seg_classes")  # from the size table and the data, not switches

# The ModelConfig fields a run may switch (ablations, speed options, architecture constants), with
# ModelConfig's types and defaults: the typed ``[model.switches]`` of an experiment config.
ModelSwitches = dataclasses.make_dataclass(
    "ModelSwitches",
    [(f.name, typing.get_type_hints(ModelConfig)[f.name], dataclasses.field(default=f.default))
     for f in dataclasses.fields(ModelConfig) if f.name not in SIZE_FIELDS],
    frozen=True, namespace={"__module__": __name__},
)

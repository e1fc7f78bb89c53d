"""Parameters and FLOPs of ASY-VRNet per part (backbone, fusion, neck, heads).

FLOPs are 2 x multiply-accumulates of convolutions, linear layers and matmuls as
`torch.utils.flop_counter.FlopCounterMode` counts them (the clustering matmuls included), for
one forward pass of a batch of one. Element-wise ops, norms, pooling and grid sampling are not
counted, as in the paper's table.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from training.model.asy_vrnet import AsyVrnet

PARTS: tuple[str, ...] = ("backbone", "fusion", "neck", "heads")


def part_of(qualified_name: str) -> str:
    """The part a parameter or module belongs to, from its name inside the model."""
    if qualified_name.startswith("backbone.fusion."):
        return "fusion"
    if qualified_name.startswith("backbone."):
        return "backbone"
    if qualified_name.startswith("neck."):
        return "neck"
    if qualified_name.startswith(("detection_head.", "segmentation_head.")):
        return "heads"
    raise ValueError(f"{qualified_name!r} belongs to no model part ({', '.join(PARTS)})")


@dataclass(frozen=True)
class PartCost:
    parameters: int
    flops: int


@dataclass(frozen=True)
class ModelSummary:
    name: str
    height: int
    width: int
    parts: dict[str, PartCost]

    @property
    def parameters(self) -> int:
        return sum(part.parameters for part in self.parts.values())

    @property
    def flops(self) -> int:
        return sum(part.flops for part in self.parts.values())

    def to_dict(self) -> dict[str, object]:
        return {
            "name": self.name,
            "input": {"height": self.height, "width": self.width},
            "parts": {name: asdict(cost) for name, cost in self.parts.items()},
            "total": {"parameters": self.parameters, "flops": self.flops},
        }


def count_flops_by_module(model: nn.Module, inputs: tuple[torch.Tensor, ...]) -> dict[str, int]:
    """FLOPs counted directly inside each module (its own ops, not its children's), keyed by
    the module's name inside `model` ("" for the model itself)."""
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(*inputs)
    root = type(model).__name__
    inclusive = {
        name.removeprefix(root).removeprefix("."): sum(counts.values())
        for name, counts in counter.get_flop_counts().items()
        if name == root or name.startswith(root + ".")
    }
    exclusive = dict(inclusive)
    for name, flops in inclusive.items():
        parent = nearest_counted_parent(name, inclusive)
        if parent is not None:
            exclusive[parent] -= flops
    return exclusive


def nearest_counted_parent(name: str, counted: dict[str, int]) -> str | None:
    """The closest enclosing module of `name` that has its own entry (containers such as
    ModuleList never run forward, so the tracker skips them)."""
    if not name:
        return None
    parts = name.split(".")
    for cut in range(len(parts) - 1, 0, -1):
        candidate = ".".join(parts[:cut])
        if candidate in counted:
            return candidate
    return ""


def summarize(model: AsyVrnet, height: int, width: int) -> ModelSummary:
    """Count parameters and FLOPs per part for a (1, 3, H, W) image and (1, 4, H, W) radar map."""
    config = model.config
    image = torch.zeros(1, config.image_channels, height, width)
    radar = torch.zeros(1, config.radar_channels, height, width)
    was_training = model.training
    model.eval()
    try:
        flops_by_module = count_flops_by_module(model, (image, radar))
    finally:
        model.train(was_training)
    parameters = dict.fromkeys(PARTS, 0)
    for name, parameter in model.named_parameters():
        parameters[part_of(name)] += parameter.numel()
    flops = dict.fromkeys(PARTS, 0)
    for name, count in flops_by_module.items():
        if count:
            flops[part_of(name + ".")] += count
    return ModelSummary(config.name, height, width, {part: PartCost(parameters[part], flops[part]) for part in PARTS})

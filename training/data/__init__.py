"""Training data: the WaterScenes dataset as model inputs and targets, augmentation, batching and
the one image normalisation (normalize.py) that training, evaluation and export share."""

from __future__ import annotations

import importlib
from typing import Any

from training.data.augment import AugmentConfig

# Loaded on first use (PEP 562): these need torch, and the experiment config imports AugmentConfig
# from here while `usv-train --help` and config checks must not pay for torch.
_LAZY = {
    "WaterScenesDataset": "dataset", "segmentation_target": "dataset", "Batch": "loader", "EpochSampler": "loader",
    "build_loader": "loader", "collate": "loader", "IMAGENET_MEAN": "normalize", "IMAGENET_STD": "normalize",
    "normalize_images": "normalize",
}


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "AugmentConfig",
    "Batch",
    "EpochSampler",
    "WaterScenesDataset",
    "build_loader",
    "collate",
    "normalize_images",
    "segmentation_target",
]

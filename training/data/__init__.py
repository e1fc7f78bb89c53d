"""Training data: the WaterScenes dataset as model inputs and targets, augmentation, batching and
the one image normalisation (normalize.py) that training, evaluation and export share."""

from __future__ import annotations

from training.data.augment import AugmentConfig
from training.data.dataset import WaterScenesDataset, segmentation_target
from training.data.loader import Batch, EpochSampler, build_loader, collate
from training.data.normalize import IMAGENET_MEAN, IMAGENET_STD, normalize_images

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

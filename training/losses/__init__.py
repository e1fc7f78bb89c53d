"""Training losses: YOLOX detection over SimOTA, focal + Dice segmentation, multi-task weighting."""

from training.losses.detection import DetectionLossTerms, YoloxLoss
from training.losses.iou import box_giou, box_iou, pairwise_giou, pairwise_iou
from training.losses.multitask import (
    MGDA,
    TASKS,
    GradNorm,
    LossWeighting,
    ManualWeighting,
    UncertaintyWeighting,
    build_weighting,
)
from training.losses.segmentation import dice_loss, focal_loss, segmentation_loss
from training.losses.simota import Assignment, simota_assign

__all__ = [
    "Assignment",
    "DetectionLossTerms",
    "GradNorm",
    "LossWeighting",
    "MGDA",
    "ManualWeighting",
    "TASKS",
    "UncertaintyWeighting",
    "YoloxLoss",
    "box_giou",
    "box_iou",
    "build_weighting",
    "dice_loss",
    "focal_loss",
    "pairwise_giou",
    "pairwise_iou",
    "segmentation_loss",
    "simota_assign",
]

"""Segmentation metrics from confusion matrices: one matrix per frame while evaluating (so the
adverse-condition subsets can sum their own frames), IoUs computed once from the sums.

Rows are ground truth, columns predictions, both in ``SEMANTIC_CLASSES`` order. A pixel whose
label is ``SEMANTIC_IGNORE`` (letterbox padding, unlabelled frames) or any value >= num_classes
counts nowhere. A class absent from both the labels and the predictions has no IoU (NaN) and is
left out of every mean: counting it as 0 or 1 would reward or punish a class that was never seen.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from edge_runtime.waterscenes.schema import SEMANTIC_CLASSES, WATER_CLASS

OBJECT_SEGMENTATION_CLASSES: tuple[str, ...] = tuple(
    name for name in SEMANTIC_CLASSES if name not in ("background", WATER_CLASS)
)


def batch_confusion(labels: Tensor, predictions: Tensor, num_classes: int) -> Tensor:
    """(B, C, C) int64 confusion matrices of a batch; labels and predictions are (B, H, W)."""
    if labels.shape != predictions.shape or labels.dim() != 3:
        raise ValueError(
            f"labels {tuple(labels.shape)} and predictions {tuple(predictions.shape)} must both be (B, H, W)"
        )
    batch = labels.shape[0]
    labels = labels.long()
    predictions = predictions.long()
    valid = (labels >= 0) & (labels < num_classes) & (predictions >= 0) & (predictions < num_classes)
    frame = torch.arange(batch, device=labels.device)[:, None, None].expand_as(labels)
    cells = (frame * num_classes + labels) * num_classes + predictions
    counts = torch.bincount(cells[valid], minlength=batch * num_classes * num_classes)
    return counts.reshape(batch, num_classes, num_classes)


def iou_per_class(confusion: np.ndarray) -> np.ndarray:
    """IoU = TP / (TP + FP + FN) per class; NaN for a class in neither labels nor predictions."""
    confusion = np.asarray(confusion, np.float64)
    if confusion.ndim != 2 or confusion.shape[0] != confusion.shape[1]:
        raise ValueError(f"a confusion matrix is square (C, C), got shape {confusion.shape}")
    true_positive = np.diag(confusion)
    union = confusion.sum(axis=0) + confusion.sum(axis=1) - true_positive
    return np.divide(true_positive, union, out=np.full_like(true_positive, np.nan), where=union > 0)


def mean_iou(confusion: np.ndarray, class_names: tuple[str, ...], classes: tuple[str, ...]) -> float:
    """Mean IoU over ``classes`` (names of ``class_names``), absent classes excluded; NaN if all absent."""
    ious = iou_per_class(confusion)
    if len(ious) != len(class_names):
        raise ValueError(f"confusion matrix has {len(ious)} classes but {len(class_names)} names were given")
    chosen = ious[[class_names.index(name) for name in classes]]
    chosen = chosen[np.isfinite(chosen)]
    return float(chosen.mean()) if chosen.size else float("nan")


def object_miou(confusion: np.ndarray, class_names: tuple[str, ...] = SEMANTIC_CLASSES) -> float:
    """The paper's object mIoU: mean IoU of the 7 object classes (not background, not water)."""
    return mean_iou(confusion, class_names, OBJECT_SEGMENTATION_CLASSES)


def drivable_miou(confusion: np.ndarray, class_names: tuple[str, ...] = SEMANTIC_CLASSES) -> float:
    """The paper's drivable-area mIoU: the IoU of the water class."""
    return mean_iou(confusion, class_names, (WATER_CLASS,))

"""Segmentation loss of the one 9-class head (background, 7 objects, water): focal + Dice, as the
reference trains it (focal alpha 0.5, gamma 2).

Pixels labelled ``ignore_index`` (255, SEMANTIC_IGNORE) contribute nothing to either term and no
gradient; a batch with no labelled pixel gives 0, never NaN. Any other label outside
[0, num_classes) is a data error and raises rather than being silently ignored.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from edge_runtime.waterscenes.schema import SEMANTIC_IGNORE

FOCAL_ALPHA = 0.5
FOCAL_GAMMA = 2.0
# Dice smoothing of 1 pixel: a class absent from both the labels and the prediction scores a
# perfect 1 instead of 0 / 0, and present classes (thousands of pixels) are not biased.
DICE_SMOOTH = 1.0


def _valid_labels(logits: Tensor, target: Tensor, ignore_index: int) -> Tensor:
    """Check shapes and label values; returns the (B, H, W) mask of labelled pixels."""
    if logits.ndim != 4 or target.shape != (logits.shape[0], *logits.shape[2:]):
        raise ValueError(
            f"segmentation logits have shape {tuple(logits.shape)} and target {tuple(target.shape)}, "
            f"expected (B, C, H, W) and (B, H, W) at the same resolution"
        )
    valid = target != ignore_index
    wrong = valid & ((target < 0) | (target >= logits.shape[1]))
    if wrong.any():
        raise ValueError(
            f"segmentation target has {int(wrong.sum())} pixels with labels such as "
            f"{int(target[wrong][0])}, outside [0, {logits.shape[1]}) and not the ignore index "
            f"{ignore_index}: fix the label mapping (semantic/label_mapping.txt)"
        )
    return valid


def focal_loss(
    logits: Tensor,
    target: Tensor,
    *,
    alpha: float = FOCAL_ALPHA,
    gamma: float = FOCAL_GAMMA,
    ignore_index: int = SEMANTIC_IGNORE,
) -> Tensor:
    """Softmax focal loss alpha * (1 - p_t)^gamma * -log p_t, mean over labelled pixels."""
    logits = logits.float()
    valid = _valid_labels(logits, target, ignore_index)
    cross_entropy = F.cross_entropy(logits, target.long(), ignore_index=ignore_index, reduction="none")
    p_true = torch.exp(-cross_entropy)
    loss = alpha * (1 - p_true) ** gamma * cross_entropy  # 0 where ignored
    return loss.sum() / valid.sum().clamp(min=1)


def dice_loss(
    logits: Tensor, target: Tensor, *, smooth: float = DICE_SMOOTH, ignore_index: int = SEMANTIC_IGNORE
) -> Tensor:
    """1 - mean over classes of the soft Dice score, over the batch's labelled pixels."""
    logits = logits.float()
    valid = _valid_labels(logits, target, ignore_index)
    num_classes = logits.shape[1]
    probabilities = torch.softmax(logits, dim=1) * valid[:, None]
    one_hot = F.one_hot(torch.where(valid, target.long(), 0), num_classes).permute(0, 3, 1, 2)
    one_hot = one_hot * valid[:, None]
    dims = (0, 2, 3)
    intersection = (probabilities * one_hot).sum(dims)
    total = probabilities.sum(dims) + one_hot.sum(dims)
    return 1 - ((2 * intersection + smooth) / (total + smooth)).mean()


def segmentation_loss(logits: Tensor, target: Tensor, *, ignore_index: int = SEMANTIC_IGNORE) -> Tensor:
    """Focal + Dice: the seg sub-task loss that the multi-task weighting receives."""
    focal = focal_loss(logits, target, ignore_index=ignore_index)
    return focal + dice_loss(logits, target, ignore_index=ignore_index)

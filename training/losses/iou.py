"""IoU and GIoU of xyxy boxes in torch, broadcasting over leading dimensions, for SimOTA's cost
and the box loss."""

from __future__ import annotations

import torch
from torch import Tensor

# Keeps 0 / 0 (two empty boxes) at 0 instead of NaN without biasing real boxes measurably.
EPS = 1e-7


def box_area(xyxy: Tensor) -> Tensor:
    """Area of (..., 4) boxes; inverted boxes count as empty."""
    return (xyxy[..., 2] - xyxy[..., 0]).clamp(min=0) * (xyxy[..., 3] - xyxy[..., 1]).clamp(min=0)


def _intersection_union(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    top_left = torch.maximum(a[..., :2], b[..., :2])
    bottom_right = torch.minimum(a[..., 2:], b[..., 2:])
    intersection = (bottom_right - top_left).clamp(min=0).prod(dim=-1)
    return intersection, box_area(a) + box_area(b) - intersection


def box_iou(a: Tensor, b: Tensor) -> Tensor:
    """Elementwise IoU of broadcastable (..., 4) boxes."""
    intersection, union = _intersection_union(a, b)
    return intersection / (union + EPS)


def box_giou(a: Tensor, b: Tensor) -> Tensor:
    """Elementwise generalised IoU (Rezatofighi et al. 2019) of broadcastable (..., 4) boxes, in [-1, 1]."""
    intersection, union = _intersection_union(a, b)
    enclosing_box = torch.cat([torch.minimum(a[..., :2], b[..., :2]), torch.maximum(a[..., 2:], b[..., 2:])], -1)
    enclosing = box_area(enclosing_box)
    return intersection / (union + EPS) - (enclosing - union) / (enclosing + EPS)


def pairwise_iou(a: Tensor, b: Tensor) -> Tensor:
    """IoU matrix (N, M) of (N, 4) and (M, 4) boxes."""
    return box_iou(a[:, None, :], b[None, :, :])


def pairwise_giou(a: Tensor, b: Tensor) -> Tensor:
    """GIoU matrix (N, M) of (N, 4) and (M, 4) boxes."""
    return box_giou(a[:, None, :], b[None, :, :])

"""Greedy non-maximum suppression in numpy: the runtime has no torch, and evaluation must rank
boxes exactly as the vessel does, so both call this one implementation."""

from __future__ import annotations

import numpy as np


class PostprocessError(ValueError):
    """Model outputs that cannot be turned into detections honestly (wrong shape, NaN, logits)."""


def check_finite(name: str, values: np.ndarray) -> None:
    """Refuse NaN/inf: dropping them would silently report "no obstacle" from a broken model."""
    bad = ~np.isfinite(values)
    if bad.any():
        rows = np.flatnonzero(bad.reshape(len(values), -1).any(axis=1))
        raise PostprocessError(
            f"{name} has {int(bad.sum())} non-finite value(s) (first at row {int(rows[0])} of "
            f"{len(values)}); the model output is corrupt: check the model file and the input "
            f"normalisation before trusting any detection"
        )


def check_boxes(xyxy: np.ndarray, name: str = "xyxy") -> np.ndarray:
    """Shape (N, 4) and finiteness of a box array; returns it as float64 for exact arithmetic."""
    xyxy = np.asarray(xyxy)
    if xyxy.ndim != 2 or xyxy.shape[1] != 4:
        raise PostprocessError(f"{name} has shape {xyxy.shape}, expected (N, 4) as x1, y1, x2, y2")
    xyxy = xyxy.astype(np.float64, copy=False)
    check_finite(name, xyxy)
    return xyxy


def iou_one_to_many(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one xyxy box against (M, 4) boxes; inverted boxes count as empty."""
    width = np.clip(np.minimum(box[2], boxes[:, 2]) - np.maximum(box[0], boxes[:, 0]), 0, None)
    height = np.clip(np.minimum(box[3], boxes[:, 3]) - np.maximum(box[1], boxes[:, 1]), 0, None)
    intersection = width * height
    area_box = max(box[2] - box[0], 0.0) * max(box[3] - box[1], 0.0)
    area_boxes = np.clip(boxes[:, 2] - boxes[:, 0], 0, None) * np.clip(boxes[:, 3] - boxes[:, 1], 0, None)
    union = area_box + area_boxes - intersection
    return np.divide(intersection, union, out=np.zeros_like(intersection), where=union > 0)


def nms(
    xyxy: np.ndarray, scores: np.ndarray, iou_threshold: float, *, max_kept: int | None = None
) -> np.ndarray:
    """Indices of the boxes greedy NMS keeps, by descending score (ties: lower index first).

    A box is suppressed when its IoU with a kept, higher-scored box is > ``iou_threshold``.
    ``max_kept`` stops after that many: greedy NMS fixes its first k survivors before looking
    further, so the result is exactly the first k of the full run.
    """
    xyxy = check_boxes(xyxy)
    scores = np.asarray(scores, np.float64)
    if scores.shape != (len(xyxy),):
        raise PostprocessError(f"scores has shape {scores.shape}, expected ({len(xyxy)},) to match xyxy")
    check_finite("scores", scores)
    if not 0.0 <= iou_threshold <= 1.0:
        raise PostprocessError(f"iou_threshold is {iou_threshold}, expected a value in [0, 1]")
    limit = len(xyxy) if max_kept is None else max_kept
    order = np.argsort(-scores, kind="stable")
    kept: list[int] = []
    while order.size and len(kept) < limit:
        best = order[0]
        kept.append(int(best))
        rest = order[1:]
        order = rest[iou_one_to_many(xyxy[best], xyxy[rest]) <= iou_threshold]
    return np.asarray(kept, np.int64)

"""The YOLO-style detection confusion matrix: which class each labelled object was detected as,
with a background row (missed objects) and column (detections of nothing).

Layout: ``matrix[predicted, true]``, (K + 1, K + 1); index K is background. Detections below
``conf_threshold`` are dropped first; a detection and an object match when their IoU is above
``iou_threshold``, each detection and each object at most once, highest IoU first.
"""

from __future__ import annotations

import numpy as np

from edge_runtime.postprocess import Detections
from edge_runtime.postprocess.nms import iou_one_to_many
from edge_runtime.waterscenes.schema import Boxes

CONFUSION_CONF_THRESHOLD = 0.25
CONFUSION_IOU_THRESHOLD = 0.45


def iou_matrix(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """(N, M) IoU of two xyxy box arrays."""
    second = np.asarray(second, np.float64).reshape(-1, 4)
    return np.array([iou_one_to_many(box, second) for box in np.asarray(first, np.float64)]).reshape(
        len(first), len(second)
    )


def match_greedy(ious: np.ndarray, iou_threshold: float) -> list[tuple[int, int]]:
    """(object, detection) pairs with IoU > threshold, each side used once, highest IoU first."""
    rows, cols = np.nonzero(ious > iou_threshold)
    order = np.argsort(-ious[rows, cols], kind="stable")
    used_rows: set[int] = set()
    used_cols: set[int] = set()
    pairs = []
    for row, col in zip(rows[order].tolist(), cols[order].tolist()):
        if row not in used_rows and col not in used_cols:
            used_rows.add(row)
            used_cols.add(col)
            pairs.append((row, col))
    return pairs


def add_frame(
    matrix: np.ndarray,
    ground_truth: Boxes,
    detections: Detections,
    conf_threshold: float = CONFUSION_CONF_THRESHOLD,
    iou_threshold: float = CONFUSION_IOU_THRESHOLD,
) -> None:
    """Count one frame into ``matrix`` (K + 1, K + 1), in place."""
    background = matrix.shape[0] - 1
    confident = detections.scores >= conf_threshold
    det_boxes, det_classes = detections.xyxy[confident], detections.classes[confident]
    pairs = match_greedy(iou_matrix(ground_truth.xyxy, det_boxes), iou_threshold)
    matched_objects = {row for row, _ in pairs}
    matched_detections = {col for _, col in pairs}
    for row, col in pairs:
        matrix[det_classes[col], ground_truth.classes[row]] += 1
    for row, true_class in enumerate(ground_truth.classes):
        if row not in matched_objects:
            matrix[background, true_class] += 1
    for col, predicted_class in enumerate(det_classes):
        if col not in matched_detections:
            matrix[predicted_class, background] += 1


def detection_confusion(
    ground_truth: list[Boxes],
    detections: list[Detections],
    num_classes: int,
    conf_threshold: float = CONFUSION_CONF_THRESHOLD,
    iou_threshold: float = CONFUSION_IOU_THRESHOLD,
) -> np.ndarray:
    """The (K + 1, K + 1) int64 matrix of all frames."""
    matrix = np.zeros((num_classes + 1, num_classes + 1), np.int64)
    for boxes, frame_detections in zip(ground_truth, detections, strict=True):
        add_frame(matrix, boxes, frame_detections, conf_threshold, iou_threshold)
    return matrix

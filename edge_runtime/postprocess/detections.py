"""Decoded model outputs to final detections (YOLOX style), shared by evaluation and the runtime
so that the metrics measure exactly what the vessel acts on."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge_runtime.postprocess.nms import PostprocessError, check_boxes, check_finite, nms

# The authors' released decoding: score = obj x cls, class-aware NMS, confidence 0.05 to evaluate and
# 0.3 to predict, at most 100 boxes (docs/reference.md, "Decoding").
EVAL_CONF_THRESHOLD = 0.05
PREDICT_CONF_THRESHOLD = 0.3
NMS_IOU_THRESHOLD = 0.5
MAX_DETECTIONS = 100

# Quantised models dequantise sigmoid outputs with rounding error; beyond this a value is not a
# probability (most likely a logit was passed).
PROBABILITY_TOLERANCE = 1e-3


@dataclass
class Detections:
    """Final boxes of one image, in input (model) pixels, sorted by descending score."""

    xyxy: np.ndarray  # (N, 4) float32
    scores: np.ndarray  # (N,) float32, obj * cls
    classes: np.ndarray  # (N,) int64 indices into DETECTION_CLASSES

    def __post_init__(self) -> None:
        self.xyxy = np.asarray(self.xyxy, np.float32).reshape(-1, 4)
        self.scores = np.asarray(self.scores, np.float32).reshape(-1)
        self.classes = np.asarray(self.classes, np.int64).reshape(-1)
        if not (len(self.xyxy) == len(self.scores) == len(self.classes)):
            raise ValueError(
                f"detections differ in length: {len(self.xyxy)} boxes, {len(self.scores)} scores, "
                f"{len(self.classes)} classes"
            )

    def __len__(self) -> int:
        return len(self.scores)

    @classmethod
    def empty(cls) -> "Detections":
        return cls(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64))


def check_probabilities(name: str, values: np.ndarray) -> np.ndarray:
    """Finite values in [0, 1] (within rounding), clipped; logits are refused with a hint."""
    values = np.asarray(values, np.float64)
    check_finite(name, values)
    if values.size and (values.min() < -PROBABILITY_TOLERANCE or values.max() > 1 + PROBABILITY_TOLERANCE):
        raise PostprocessError(
            f"{name} has values in [{values.min():.4g}, {values.max():.4g}], expected probabilities "
            f"in [0, 1]: apply a sigmoid to the model's logits first"
        )
    return np.clip(values, 0.0, 1.0)


def postprocess(
    boxes_xyxy: np.ndarray,
    obj: np.ndarray,
    cls: np.ndarray,
    *,
    conf_threshold: float = EVAL_CONF_THRESHOLD,
    iou_threshold: float = NMS_IOU_THRESHOLD,
    max_detections: int = MAX_DETECTIONS,
    class_agnostic: bool = False,
) -> Detections:
    """Detections of one image from its A decoded anchors.

    ``boxes_xyxy`` (A, 4) input pixels, ``obj`` (A,) and ``cls`` (A, nc) probabilities. Each anchor
    votes for its best class with score obj * cls; anchors with score >= ``conf_threshold`` go
    through NMS (per class unless ``class_agnostic``); the best ``max_detections`` survive.
    Any NaN or inf in the inputs raises PostprocessError rather than being dropped.
    """
    boxes = check_boxes(boxes_xyxy, "boxes_xyxy")
    num_anchors = len(boxes)
    obj = check_probabilities("obj", obj)
    cls = check_probabilities("cls", cls)
    if obj.shape != (num_anchors,):
        raise PostprocessError(f"obj has shape {obj.shape}, expected ({num_anchors},) to match boxes_xyxy")
    if cls.ndim != 2 or len(cls) != num_anchors or cls.shape[1] == 0:
        raise PostprocessError(f"cls has shape {cls.shape}, expected ({num_anchors}, num_classes >= 1)")
    if not 0.0 <= conf_threshold <= 1.0:
        raise PostprocessError(f"conf_threshold is {conf_threshold}, expected a value in [0, 1]")
    if max_detections < 0:
        raise PostprocessError(f"max_detections is {max_detections}, expected >= 0")

    classes = cls.argmax(axis=1)
    scores = obj * cls[np.arange(num_anchors), classes]
    candidates = np.flatnonzero(scores >= conf_threshold)
    boxes, scores, classes = boxes[candidates], scores[candidates], classes[candidates]
    if len(candidates) == 0:
        return Detections.empty()
    # Class-aware NMS in one call: shift each class into its own disjoint region of the plane.
    nms_boxes = boxes
    if not class_agnostic:
        span = boxes.max() - boxes.min() + 1.0
        nms_boxes = boxes - boxes.min() + (classes * span)[:, None]
    kept = nms(nms_boxes, scores, iou_threshold, max_kept=max_detections)
    return Detections(boxes[kept], scores[kept], classes[kept])

"""`evaluate(model, loader)`: the model's detections and segmentation over a dataset, scored the
way the paper scores them (COCO box metrics, object and drivable mIoU, the adverse-condition
table) plus the detection confusion matrix and a few frames kept for overlays.

The pipeline is the vessel's: normalise -> model -> ``decode_outputs`` -> sigmoid ->
``edge_runtime.postprocess.postprocess`` (the one NMS). Boxes stay in input (letterboxed) pixels.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from edge_runtime.postprocess import EVAL_CONF_THRESHOLD, MAX_DETECTIONS, NMS_IOU_THRESHOLD, Detections, postprocess
from edge_runtime.waterscenes.schema import DETECTION_CLASSES, SEMANTIC_CLASSES, Boxes
from training.data.normalize import normalize_images
from training.decode import decode_outputs
from training.evaluation import conditions as adverse
from training.evaluation.coco import CocoEvaluation, CocoMetrics
from training.evaluation.detection_confusion import (
    CONFUSION_CONF_THRESHOLD,
    CONFUSION_IOU_THRESHOLD,
    detection_confusion,
)
from training.evaluation.segmentation import batch_confusion, drivable_miou, iou_per_class, object_miou

DEFAULT_OVERLAY_FRAMES = 4


@dataclass
class BatchPrediction:
    """What the model says about one batch: final detections and the per-pixel class."""

    detections: list[Detections]
    segmentation: Tensor  # (B, H, W) int64 argmax over the segmentation classes


@dataclass
class FrameOverlay:
    """One frame kept for drawing: the model's input image and what it predicted."""

    frame_id: str
    image_rgb: np.ndarray  # (H, W, 3) uint8, letterboxed input
    detections: Detections
    segmentation: np.ndarray  # (H, W) predicted class indices
    ground_truth: Boxes


@dataclass
class AdverseRow:
    """One row of the paper's adverse-condition table."""

    frames: int
    objects: int
    map50_95: float
    map50: float
    object_miou: float
    drivable_miou: float


@dataclass
class EvalReport:
    """Everything one evaluation measured. NaN marks a metric with nothing to measure (no labelled
    objects, no labelled pixels of a class); ``to_dict`` writes it as null."""

    frames: int
    objects_per_class: np.ndarray  # (K,)
    class_names: tuple[str, ...]
    input_size: tuple[int, int]
    settings: dict[str, float | int]
    coco: CocoMetrics
    segmentation_classes: tuple[str, ...]
    segmentation_confusion: np.ndarray  # (C, C) rows = labels, columns = predictions
    detection_confusion: np.ndarray  # (K + 1, K + 1) matrix[predicted, true], last = background
    adverse: dict[str, AdverseRow]
    overlays: list[FrameOverlay] = field(default_factory=list, repr=False)

    @property
    def object_miou(self) -> float:
        return object_miou(self.segmentation_confusion, self.segmentation_classes)

    @property
    def drivable_miou(self) -> float:
        return drivable_miou(self.segmentation_confusion, self.segmentation_classes)

    def headline(self) -> dict[str, float]:
        """The paper's four numbers plus mAP50: what the trainer ranks checkpoints by."""
        return {
            "map50_95": self.coco.map50_95,
            "map50": self.coco.map50,
            "ar50_95": self.coco.ar50_95,
            "object_miou": self.object_miou,
            "drivable_miou": self.drivable_miou,
        }

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-safe data (NaN -> None); curves and overlays are left to the plots."""
        coco = self.coco
        segmentation_ious = iou_per_class(self.segmentation_confusion)
        report = {
            "frames": self.frames,
            "objects": int(self.objects_per_class.sum()),
            "input_size": list(self.input_size),
            "settings": dict(self.settings),
            "headline": self.headline(),
            "detection": {
                "map50_95": coco.map50_95,
                "map50": coco.map50,
                "map75": coco.map75,
                "ar50_95": coco.ar50_95,
                "map50_95_small": coco.map50_95_small,
                "map50_small": coco.map50_small,
                "map50_medium": coco.map50_medium,
                "map50_large": coco.map50_large,
                "per_class": {
                    name: {
                        "objects": int(self.objects_per_class[k]),
                        "ap50_95": float(coco.ap50_95_per_class[k]),
                        "ap50": float(coco.ap50_per_class[k]),
                    }
                    for k, name in enumerate(self.class_names)
                },
            },
            "segmentation": {
                "object_miou": self.object_miou,
                "drivable_miou": self.drivable_miou,
                "iou_per_class": {name: float(iou) for name, iou in zip(self.segmentation_classes, segmentation_ious)},
                "confusion": {
                    "labels": list(self.segmentation_classes),
                    "layout": "matrix[true][predicted], pixels",
                    "matrix": self.segmentation_confusion.tolist(),
                },
            },
            "detection_confusion": {
                "labels": [*self.class_names, "background"],
                "layout": "matrix[predicted][true], objects",
                "conf_threshold": CONFUSION_CONF_THRESHOLD,
                "iou_threshold": CONFUSION_IOU_THRESHOLD,
                "matrix": self.detection_confusion.tolist(),
            },
            "adverse": {name: vars(row).copy() for name, row in self.adverse.items()},
        }
        return json_safe(report)


def json_safe(value: Any) -> Any:
    """NaN and inf become None (JSON has neither); numpy scalars become Python numbers."""
    if isinstance(value, dict):
        return {key: json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(item) for item in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def detection_class_names(num_classes: int) -> tuple[str, ...]:
    return DETECTION_CLASSES if num_classes == len(DETECTION_CLASSES) else tuple(f"class_{k}" for k in range(num_classes))


@torch.no_grad()
def predict_batch(
    model: nn.Module,
    batch: Any,
    *,
    conf_threshold: float = EVAL_CONF_THRESHOLD,
    iou_threshold: float = NMS_IOU_THRESHOLD,
    max_detections: int = MAX_DETECTIONS,
) -> BatchPrediction:
    """Run the model on a collated batch (already on the model's device) and post-process it
    exactly as the runtime does."""
    output = model(normalize_images(batch.images), batch.radar)
    decoded = decode_outputs(output.detection, model.strides)
    boxes = decoded.boxes_xyxy.float().cpu().numpy()
    objectness = decoded.obj_logits.float().sigmoid().cpu().numpy()
    class_probabilities = decoded.cls_logits.float().sigmoid().cpu().numpy()
    detections = [
        postprocess(
            boxes[i], objectness[i], class_probabilities[i],
            conf_threshold=conf_threshold, iou_threshold=iou_threshold, max_detections=max_detections,
        )
        for i in range(len(boxes))
    ]
    return BatchPrediction(detections, output.segmentation.argmax(dim=1))


def check_model_device(model: nn.Module, device: str | torch.device) -> None:
    """Name the mismatch up front instead of letting the first convolution fail obscurely."""
    parameter = next(model.parameters(), None)
    if parameter is not None and parameter.device.type != torch.device(device).type:
        raise ValueError(
            f"the model is on {parameter.device} but evaluation runs on {device}: call model.to({str(device)!r}) first"
        )


def adverse_row(
    frames: np.ndarray, objects: int, map50_95: float, map50: float, frame_confusions: np.ndarray
) -> AdverseRow:
    """A table row: the subset's box metrics, and mIoUs from its frames' summed confusion."""
    confusion = frame_confusions[frames].sum(axis=0)
    return AdverseRow(
        frames=len(frames),
        objects=objects,
        map50_95=map50_95,
        map50=map50,
        object_miou=object_miou(confusion, SEMANTIC_CLASSES),
        drivable_miou=drivable_miou(confusion, SEMANTIC_CLASSES),
    )


def evaluate(
    model: nn.Module,
    loader: Iterable[Any],
    *,
    device: str | torch.device = "cpu",
    conf_threshold: float = EVAL_CONF_THRESHOLD,
    iou_threshold: float = NMS_IOU_THRESHOLD,
    max_detections: int = MAX_DETECTIONS,
    progress: bool = True,
    overlay_frames: int = DEFAULT_OVERLAY_FRAMES,
) -> EvalReport:
    """Score ``model`` on every batch of ``loader`` (``Batch``es collated by training/data/loader.py).

    The model must already be on ``device``; it is put in eval mode for the run and given back
    in the mode it came in. Frames are evaluated at the loader's input size. ``overlay_frames``
    frames, spread over the loader, are kept for drawing.
    """
    check_model_device(model, device)
    num_seg_classes = int(model.num_seg_classes)
    if num_seg_classes != len(SEMANTIC_CLASSES):
        raise ValueError(
            f"the model segments {num_seg_classes} classes but the metrics need the {len(SEMANTIC_CLASSES)} "
            f"of SEMANTIC_CLASSES {SEMANTIC_CLASSES} (object mIoU and water IoU are defined on them)"
        )
    class_names = detection_class_names(int(model.num_classes))
    dataset = getattr(loader, "dataset", None)
    total_frames = len(dataset) if dataset is not None and hasattr(dataset, "__len__") else 0
    overlay_every = max(1, total_frames // overlay_frames) if overlay_frames > 0 else 0

    ground_truth: list[Boxes] = []
    detections: list[Detections] = []
    frame_confusions: list[np.ndarray] = []
    frame_conditions: list[dict[str, str]] = []
    overlays: list[FrameOverlay] = []
    input_size = (0, 0)
    was_training = model.training
    model.eval()
    try:
        for batch in tqdm(loader, desc="evaluate", unit="batch", disable=not progress):
            batch = batch.to(device)
            prediction = predict_batch(
                model, batch,
                conf_threshold=conf_threshold, iou_threshold=iou_threshold, max_detections=max_detections,
            )
            input_size = (int(batch.images.shape[-1]), int(batch.images.shape[-2]))
            frame_confusions.extend(
                batch_confusion(batch.segmentation, prediction.segmentation, num_seg_classes).cpu().numpy()
            )
            for i, frame_detections in enumerate(prediction.detections):
                boxes = Boxes(batch.boxes[i].cpu().numpy(), batch.classes[i].cpu().numpy())
                index = len(ground_truth)
                ground_truth.append(boxes)
                detections.append(frame_detections)
                frame_conditions.append(dict(batch.conditions[i]))
                if overlay_every and index % overlay_every == 0 and len(overlays) < overlay_frames:
                    overlays.append(FrameOverlay(
                        frame_id=batch.frame_ids[i],
                        image_rgb=batch.images[i].permute(1, 2, 0).cpu().numpy().copy(),
                        detections=frame_detections,
                        segmentation=prediction.segmentation[i].cpu().numpy(),
                        ground_truth=boxes,
                    ))
    finally:
        model.train(was_training)
    if not ground_truth:
        raise ValueError("the loader yielded no frames: check the split (usv-train dataset check ROOT --split SPLIT)")

    coco = CocoEvaluation(ground_truth, detections, len(class_names))
    confusions = np.stack(frame_confusions)
    overall = coco.metrics()
    rows: dict[str, AdverseRow] = {}
    for name, predicate in adverse.FRAME_CONDITIONS.items():
        frames = adverse.frames_where(frame_conditions, predicate)
        metrics = coco.metrics(frames)
        objects = int(coco.objects_per_frame[frames].sum())
        rows[name] = adverse_row(frames, objects, metrics.map50_95, metrics.map50, confusions)
    # small objects: COCO's area range over all frames; segmentation of the frames that hold them
    small_objects = int(sum(adverse.small_object_mask(boxes).sum() for boxes in ground_truth))
    rows["small"] = adverse_row(
        adverse.frames_with_small_objects(ground_truth), small_objects,
        overall.map50_95_small, overall.map50_small, confusions,
    )
    objects_per_class = np.bincount(
        np.concatenate([boxes.classes for boxes in ground_truth]), minlength=len(class_names)
    )[: len(class_names)]
    return EvalReport(
        frames=len(ground_truth),
        objects_per_class=objects_per_class,
        class_names=class_names,
        input_size=input_size,
        settings={"conf_threshold": conf_threshold, "iou_threshold": iou_threshold, "max_detections": max_detections},
        coco=overall,
        segmentation_classes=SEMANTIC_CLASSES,
        segmentation_confusion=confusions.sum(axis=0),
        detection_confusion=detection_confusion(ground_truth, detections, len(class_names)),
        adverse=rows,
        overlays=overlays,
    )

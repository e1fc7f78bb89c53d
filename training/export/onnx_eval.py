"""Scoring exported models the way `usv-train eval` scores checkpoints, through the vessel's own path.

Each frame of the split is preprocessed once by the dataset (unaugmented: exactly the runtime's
letterbox and REVP), run through every model with ``OnnxModel.run`` and post-processed by
``edge_runtime.postprocess``; the metrics are ``training.evaluation``'s (``CocoEvaluation`` over
pycocotools, ``batch_confusion`` and its mIoUs), so an FP32 export, its INT8 copy and the
checkpoint are compared on one ruler.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from edge_runtime.inference import OnnxModel
from edge_runtime.model_metadata import ModelMetadata
from edge_runtime.postprocess import EVAL_CONF_THRESHOLD, MAX_DETECTIONS, NMS_IOU_THRESHOLD, Detections, postprocess
from edge_runtime.waterscenes.schema import SEMANTIC_CLASSES, Boxes
from training.data.dataset import WaterScenesDataset
from training.evaluation.coco import CocoEvaluation, CocoMetrics
from training.evaluation.segmentation import batch_confusion, drivable_miou, object_miou


@dataclass
class OnnxEvaluation:
    """One model's metrics on a split; ``headline`` has the keys of ``EvalReport.headline``."""

    model: Path
    precision: str
    frames: int
    objects: int
    coco: CocoMetrics
    segmentation_confusion: np.ndarray  # (C, C) rows = labels, columns = predictions
    segmentation_classes: tuple[str, ...]
    inference_ms: list[float]

    def headline(self) -> dict[str, float]:
        return {
            "map50_95": self.coco.map50_95,
            "map50": self.coco.map50,
            "ar50_95": self.coco.ar50_95,
            "object_miou": object_miou(self.segmentation_confusion, self.segmentation_classes),
            "drivable_miou": drivable_miou(self.segmentation_confusion, self.segmentation_classes),
        }

    @property
    def median_inference_ms(self) -> float:
        return statistics.median(self.inference_ms)


def check_same_inputs(models: Sequence[OnnxModel]) -> ModelMetadata:
    """Models compared on one pass over the data must be fed identically; the first one's metadata."""
    first = models[0].metadata
    for model in models[1:]:
        other = model.metadata
        for field in ("input_size", "radar_frames", "revp", "letterbox_pad_value", "detection_classes",
                      "segmentation_classes"):
            if getattr(other, field) != getattr(first, field):
                raise ValueError(
                    f"{model.path} and {models[0].path} differ in {field} ({getattr(other, field)!r} vs "
                    f"{getattr(first, field)!r}): they cannot be compared on the same inputs"
                )
    if first.segmentation_classes != SEMANTIC_CLASSES:
        raise ValueError(
            f"{models[0].path}: segmentation classes {first.segmentation_classes} are not the dataset's "
            f"{SEMANTIC_CLASSES}; the mIoUs would compare different classes"
        )
    return first


def evaluation_dataset(metadata: ModelMetadata, root: str | Path, split: str) -> WaterScenesDataset:
    """The split as the model's metadata says to feed it, unaugmented."""
    return WaterScenesDataset(
        root, split, input_size=metadata.input_size, radar_frames=metadata.radar_frames, revp=metadata.revp,
        augment=None,
    )


def evaluate_onnx(
    models: Sequence[OnnxModel],
    dataset: WaterScenesDataset,
    *,
    conf_threshold: float = EVAL_CONF_THRESHOLD,
    iou_threshold: float = NMS_IOU_THRESHOLD,
    max_detections: int = MAX_DETECTIONS,
    progress: bool = True,
) -> list[OnnxEvaluation]:
    """Every model on every frame of ``dataset`` (each frame loaded once), one evaluation per model."""
    if not models:
        raise ValueError("evaluate_onnx needs at least one model")
    metadata = check_same_inputs(models)
    num_classes = len(metadata.detection_classes)
    num_seg = len(metadata.segmentation_classes)
    ground_truth: list[Boxes] = []
    detections: list[list[Detections]] = [[] for _ in models]
    confusions = [np.zeros((num_seg, num_seg), np.int64) for _ in models]
    timings: list[list[float]] = [[] for _ in models]
    for index in tqdm(range(len(dataset)), desc="evaluate onnx", unit="frame", disable=not progress):
        item = dataset[index]
        image_bgr = np.ascontiguousarray(item["image"].permute(1, 2, 0).numpy()[..., ::-1])
        revp = item["radar"].numpy()
        labels = item["segmentation"][None]
        ground_truth.append(Boxes(item["boxes"].numpy(), item["classes"].numpy()))
        for k, model in enumerate(models):
            start = time.perf_counter()
            raw = model.run(image_bgr, revp)
            timings[k].append((time.perf_counter() - start) * 1e3)
            detections[k].append(postprocess(
                raw.boxes, raw.obj, raw.cls,
                conf_threshold=conf_threshold, iou_threshold=iou_threshold, max_detections=max_detections,
            ))
            predictions = torch.from_numpy(raw.seg_map.astype(np.int64))[None]
            confusions[k] += batch_confusion(labels, predictions, num_seg)[0].numpy()
    objects = int(sum(len(boxes) for boxes in ground_truth))
    return [
        OnnxEvaluation(
            model=model.path, precision=model.metadata.precision, frames=len(ground_truth), objects=objects,
            coco=CocoEvaluation(ground_truth, detections[k], num_classes).metrics(),
            segmentation_confusion=confusions[k], segmentation_classes=metadata.segmentation_classes,
            inference_ms=timings[k],
        )
        for k, model in enumerate(models)
    ]

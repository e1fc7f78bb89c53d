"""COCO box metrics computed by pycocotools itself (never re-implemented here), from in-memory
ground truth and detections in input (letterboxed) pixels, so COCO's "small" (area < 32^2) is
measured at the evaluated size.

Frame ``i`` is COCO image ``i + 1`` and detection class ``k`` is COCO category ``k + 1``: COCO
ids are positive. Every metric that has nothing to measure (no labelled object in the frames or
class asked for) is NaN, never 0: "no data" must not read as "the model finds nothing".
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval, Params

from edge_runtime.postprocess import Detections
from edge_runtime.waterscenes.schema import Boxes

# Indices into COCOeval's precision/recall arrays: areaRng (all, small, medium, large),
# maxDets (1, 10, 100) and iouThrs (0.50, 0.55, ..., 0.95).
AREA_ALL, AREA_SMALL, AREA_MEDIUM, AREA_LARGE = 0, 1, 2, 3
MAX_DETS_100 = 2
IOU_50, IOU_75 = 0, 5
SMALL_AREA = 32.0**2  # COCO's "small" upper bound, in squared pixels


@dataclass
class CocoMetrics:
    """The numbers of one COCOeval run (frames subset or all)."""

    map50_95: float
    map50: float
    map75: float
    ar50_95: float  # COCO AR@100 averaged over IoU 0.50:0.95
    map50_95_small: float
    map50_small: float
    map50_medium: float  # 32^2 <= area < 96^2
    map50_large: float  # area >= 96^2
    ap50_95_per_class: np.ndarray  # (K,), NaN for a class without labelled objects
    ap50_per_class: np.ndarray  # (K,)
    precision_iou50: np.ndarray  # (101, K) precision at COCO's recall thresholds, IoU 0.5, -1 = no objects
    recall_thresholds: np.ndarray  # (101,)


def mean_valid(values: np.ndarray) -> float:
    """Mean over the entries COCOeval filled (it writes -1 where a class or area has no objects)."""
    valid = values[values > -1]
    return float(valid.mean()) if valid.size else float("nan")


def xyxy_to_xywh(xyxy: np.ndarray) -> np.ndarray:
    xyxy = np.asarray(xyxy, np.float64).reshape(-1, 4)
    return np.concatenate([xyxy[:, :2], xyxy[:, 2:] - xyxy[:, :2]], axis=1)


def quiet_coco(dataset: dict) -> COCO:
    """A COCO object from an in-memory dict, without pycocotools' progress prints on stdout
    (`usv-train eval --json` must print exactly one JSON object)."""
    coco = COCO()
    coco.dataset = dataset
    with contextlib.redirect_stdout(io.StringIO()):
        coco.createIndex()
    return coco


class CocoEvaluation:
    """Ground truth and detections of a whole evaluation, converted once; ``metrics(frames)``
    runs COCOeval on any subset of frames (the adverse-condition table)."""

    def __init__(
        self, ground_truth: Sequence[Boxes], detections: Sequence[Detections], num_classes: int
    ) -> None:
        if len(ground_truth) != len(detections):
            raise ValueError(
                f"{len(ground_truth)} frames of ground truth but {len(detections)} of detections: "
                "pass one Detections per labelled frame, in the same order"
            )
        self.num_frames = len(ground_truth)
        self.num_classes = num_classes
        images = [{"id": i + 1} for i in range(self.num_frames)]
        categories = [{"id": k + 1, "name": str(k)} for k in range(num_classes)]
        self.ground_truth = quiet_coco(
            {"images": images, "categories": categories, "annotations": self._annotations(ground_truth, "ground truth")}
        )
        self.detections = quiet_coco(
            {"images": images, "categories": categories, "annotations": self._annotations(detections, "detections")}
        )
        self.objects_per_frame = np.array([len(boxes) for boxes in ground_truth], np.int64)

    def _annotations(self, frames: Sequence[Boxes] | Sequence[Detections], what: str) -> list[dict]:
        annotations: list[dict] = []
        for index, frame in enumerate(frames):
            classes = np.asarray(frame.classes)
            outside = classes[(classes < 0) | (classes >= self.num_classes)]
            if outside.size:
                raise ValueError(
                    f"{what} of frame {index}: class {int(outside[0])} is outside 0..{self.num_classes - 1}; "
                    "the model and the dataset must agree on the number of detection classes"
                )
            scores = getattr(frame, "scores", None)
            for row, (box, cls) in enumerate(zip(xyxy_to_xywh(frame.xyxy), classes)):
                annotation = {
                    "id": len(annotations) + 1,
                    "image_id": index + 1,
                    "category_id": int(cls) + 1,
                    "bbox": [float(v) for v in box],
                    "area": float(max(box[2], 0.0) * max(box[3], 0.0)),
                    "iscrowd": 0,
                }
                if scores is not None:
                    annotation["score"] = float(scores[row])
                annotations.append(annotation)
        return annotations

    def metrics(self, frames: Sequence[int] | None = None) -> CocoMetrics:
        """COCOeval (bbox, maxDets 1/10/100) over ``frames`` (indices; None = all)."""
        image_ids = list(range(1, self.num_frames + 1)) if frames is None else [int(i) + 1 for i in frames]
        if not image_ids or not self.ground_truth.getAnnIds(imgIds=image_ids):
            return self.empty_metrics()
        evaluation = COCOeval(self.ground_truth, self.detections, iouType="bbox")
        evaluation.params.imgIds = image_ids
        evaluation.params.catIds = list(range(1, self.num_classes + 1))
        with contextlib.redirect_stdout(io.StringIO()):
            evaluation.evaluate()
            evaluation.accumulate()
        precision = evaluation.eval["precision"]  # (T, R, K, A, M)
        recall = evaluation.eval["recall"]  # (T, K, A, M)
        all_100 = precision[:, :, :, AREA_ALL, MAX_DETS_100]
        return CocoMetrics(
            map50_95=mean_valid(all_100),
            map50=mean_valid(all_100[IOU_50]),
            map75=mean_valid(all_100[IOU_75]),
            ar50_95=mean_valid(recall[:, :, AREA_ALL, MAX_DETS_100]),
            map50_95_small=mean_valid(precision[:, :, :, AREA_SMALL, MAX_DETS_100]),
            map50_small=mean_valid(precision[IOU_50, :, :, AREA_SMALL, MAX_DETS_100]),
            map50_medium=mean_valid(precision[IOU_50, :, :, AREA_MEDIUM, MAX_DETS_100]),
            map50_large=mean_valid(precision[IOU_50, :, :, AREA_LARGE, MAX_DETS_100]),
            ap50_95_per_class=np.array([mean_valid(all_100[:, :, k]) for k in range(self.num_classes)]),
            ap50_per_class=np.array([mean_valid(all_100[IOU_50, :, k]) for k in range(self.num_classes)]),
            precision_iou50=all_100[IOU_50].copy(),
            recall_thresholds=np.asarray(evaluation.params.recThrs, np.float64),
        )

    def empty_metrics(self) -> CocoMetrics:
        """What a subset without labelled objects measures: nothing (all NaN, curves -1)."""
        nan = float("nan")
        per_class = np.full(self.num_classes, nan)
        recall_thresholds = np.asarray(Params(iouType="bbox").recThrs, np.float64)
        return CocoMetrics(
            nan, nan, nan, nan, nan, nan, nan, nan, per_class, per_class.copy(),
            np.full((len(recall_thresholds), self.num_classes), -1.0), recall_thresholds,
        )

"""The numpy post-processing that the runtime and evaluation share: NMS and YOLOX-style scoring."""

from __future__ import annotations

import numpy as np
import pytest

from edge_runtime.postprocess import (
    MAX_DETECTIONS,
    Detections,
    PostprocessError,
    nms,
    postprocess,
)


def loop_iou(a: np.ndarray, b: np.ndarray) -> float:
    width = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    height = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = width * height
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def loop_nms(boxes: np.ndarray, scores: np.ndarray, threshold: float) -> list[int]:
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    kept: list[int] = []
    for i in order:
        if all(loop_iou(boxes[i], boxes[k]) <= threshold for k in kept):
            kept.append(i)
    return kept


def random_boxes(rng: np.random.Generator, n: int, extent: float = 100.0) -> np.ndarray:
    top_left = rng.uniform(0, extent, (n, 2))
    size = rng.uniform(2, extent / 3, (n, 2))
    return np.concatenate([top_left, top_left + size], axis=1).astype(np.float32)


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("threshold", [0.0, 0.3, 0.5, 0.9])
def test_nms_matches_loop_reference(seed: int, threshold: float) -> None:
    rng = np.random.default_rng(seed)
    boxes = random_boxes(rng, 80)
    scores = rng.uniform(0, 1, 80).astype(np.float32)
    scores[::7] = scores[0]  # ties must resolve by index, like the reference
    kept = nms(boxes, scores, threshold)
    assert kept.dtype == np.int64
    assert kept.tolist() == loop_nms(boxes.astype(np.float64), scores.astype(np.float64), threshold)


def test_nms_max_kept_is_prefix_of_full_run() -> None:
    rng = np.random.default_rng(11)
    boxes = random_boxes(rng, 200, extent=300)
    scores = rng.uniform(0, 1, 200)
    full = nms(boxes, scores, 0.5)
    assert len(full) > 20
    assert nms(boxes, scores, 0.5, max_kept=20).tolist() == full[:20].tolist()


def test_nms_empty_and_bad_input() -> None:
    assert nms(np.zeros((0, 4)), np.zeros(0), 0.5).shape == (0,)
    with pytest.raises(PostprocessError, match="scores has shape"):
        nms(np.zeros((3, 4)), np.zeros(2), 0.5)
    with pytest.raises(PostprocessError, match=r"xyxy has shape \(3, 5\)"):
        nms(np.zeros((3, 5)), np.zeros(3), 0.5)
    with pytest.raises(PostprocessError, match="iou_threshold"):
        nms(np.zeros((1, 4)), np.zeros(1), 1.5)


def one_hot_cls(classes: list[int], num_classes: int = 7, value: float = 1.0) -> np.ndarray:
    cls = np.full((len(classes), num_classes), 0.01, np.float32)
    cls[np.arange(len(classes)), classes] = value
    return cls


def test_postprocess_scores_best_class_times_objectness() -> None:
    boxes = np.array([[0, 0, 10, 10], [50, 50, 60, 60]], np.float32)
    obj = np.array([0.8, 0.5], np.float32)
    cls = one_hot_cls([3, 5], value=0.5)
    result = postprocess(boxes, obj, cls)
    assert isinstance(result, Detections)
    assert result.classes.tolist() == [3, 5]
    np.testing.assert_allclose(result.scores, [0.4, 0.25], rtol=1e-6)
    np.testing.assert_array_equal(result.xyxy, boxes)
    assert (result.xyxy.dtype, result.scores.dtype, result.classes.dtype) == (np.float32, np.float32, np.int64)


def test_postprocess_confidence_threshold_is_inclusive() -> None:
    boxes = np.array([[0, 0, 10, 10], [50, 50, 60, 60], [100, 100, 110, 110]], np.float32)
    obj = np.array([0.5, 0.5, 0.5], np.float32)
    cls = one_hot_cls([0, 0, 0])
    cls[:, 0] = [0.6, 0.6000001, 0.59]  # scores 0.3, just above, just below
    result = postprocess(boxes, obj, cls, conf_threshold=0.3)
    assert sorted(result.xyxy[:, 0].tolist()) == [0.0, 50.0]


def test_postprocess_is_class_aware_unless_told_otherwise() -> None:
    # Two nearly identical boxes: a boat and a buoy in one place are two obstacles.
    boxes = np.array([[10, 10, 50, 50], [11, 11, 51, 51], [12, 12, 52, 52]], np.float32)
    obj = np.array([0.9, 0.8, 0.7], np.float32)
    cls = one_hot_cls([4, 1, 4])
    aware = postprocess(boxes, obj, cls)
    assert aware.classes.tolist() == [4, 1]
    np.testing.assert_array_equal(aware.xyxy, boxes[:2])
    agnostic = postprocess(boxes, obj, cls, class_agnostic=True)
    assert agnostic.classes.tolist() == [4]


def test_postprocess_class_aware_with_negative_coordinates() -> None:
    # Letterbox padding can push boxes to negative pixels; classes must still never interact.
    boxes = np.array([[0, 0, 10, 10], [-11, -11, -1, -1], [-10, -10, 0, 0]], np.float32)
    obj = np.array([0.9, 0.8, 0.7], np.float32)
    result = postprocess(boxes, obj, one_hot_cls([0, 1, 1]))
    assert result.classes.tolist() == [0, 1]
    np.testing.assert_array_equal(result.xyxy, boxes[:2])


def test_postprocess_caps_at_max_detections_keeping_the_best() -> None:
    rng = np.random.default_rng(3)
    count = 150
    corners = np.stack([np.arange(count) * 20.0, np.zeros(count)], axis=1)  # disjoint boxes
    boxes = np.concatenate([corners, corners + 10], axis=1).astype(np.float32)
    obj = rng.uniform(0.2, 1.0, count).astype(np.float32)
    cls = one_hot_cls(list(rng.integers(0, 7, count)))
    result = postprocess(boxes, obj, cls)
    assert len(result) == MAX_DETECTIONS
    best = np.sort(obj)[::-1][:MAX_DETECTIONS]
    np.testing.assert_allclose(result.scores, best, rtol=1e-6)
    assert len(postprocess(boxes, obj, cls, max_detections=7)) == 7


def test_postprocess_empty_and_all_below_threshold() -> None:
    empty = postprocess(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros((0, 7), np.float32))
    assert len(empty) == 0 and empty.xyxy.shape == (0, 4)
    low = postprocess(np.array([[0, 0, 5, 5]], np.float32), np.array([0.1]), one_hot_cls([2], value=0.1))
    assert len(low) == 0


@pytest.mark.parametrize("field", ["boxes", "obj", "cls"])
def test_postprocess_rejects_nan_naming_the_field_and_row(field: str) -> None:
    boxes = np.array([[0, 0, 10, 10], [20, 20, 30, 30]], np.float32)
    obj = np.array([0.9, 0.9], np.float32)
    cls = one_hot_cls([0, 1])
    corrupted = {"boxes": boxes, "obj": obj, "cls": cls}[field]
    corrupted.reshape(2, -1)[1, -1] = np.nan
    with pytest.raises(PostprocessError, match=rf"{field}\w* has 1 non-finite value\(s\) \(first at row 1 of 2\)"):
        postprocess(boxes, obj, cls)


def test_postprocess_rejects_logits_and_bad_shapes() -> None:
    boxes = np.array([[0, 0, 10, 10]], np.float32)
    with pytest.raises(PostprocessError, match="apply a sigmoid"):
        postprocess(boxes, np.array([2.5]), one_hot_cls([0]))
    with pytest.raises(PostprocessError, match=r"obj has shape \(2,\)"):
        postprocess(boxes, np.array([0.5, 0.5]), one_hot_cls([0]))
    with pytest.raises(PostprocessError, match="cls has shape"):
        postprocess(boxes, np.array([0.5]), np.zeros(1))
    with pytest.raises(PostprocessError, match="conf_threshold"):
        postprocess(boxes, np.array([0.5]), one_hot_cls([0]), conf_threshold=-1)


def test_postprocess_accepts_dequantisation_rounding_above_one() -> None:
    boxes = np.array([[0, 0, 10, 10]], np.float32)
    result = postprocess(boxes, np.array([1.0000002]), one_hot_cls([0], value=1.0000002))
    assert result.scores.tolist() == [1.0]

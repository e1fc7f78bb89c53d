"""SimOTA assignment on hand-made anchors, predictions and gt boxes."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from training.losses.iou import pairwise_iou
from training.losses.simota import _class_cost, simota_assign

NUM_CLASSES = 3


def grid_anchors(size: int = 64, stride: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    cells = torch.arange(size // stride, dtype=torch.float32)
    y, x = torch.meshgrid(cells, cells, indexing="ij")
    centres = (torch.stack([x, y], -1).reshape(-1, 2) + 0.5) * stride
    return centres, torch.full((len(centres),), float(stride))


def concentric_box(gt: list[float], iou: float) -> list[float]:
    """A box inside ``gt`` with the same centre whose IoU with it is ``iou``."""
    cx, cy = (gt[0] + gt[2]) / 2, (gt[1] + gt[3]) / 2
    half_w, half_h = (gt[2] - gt[0]) / 2 * math.sqrt(iou), (gt[3] - gt[1]) / 2 * math.sqrt(iou)
    return [cx - half_w, cy - half_h, cx + half_w, cy + half_h]


def assign(pred, centres, strides, gt, classes, cls_logits=None):
    pred = torch.as_tensor(pred, dtype=torch.float32)
    if cls_logits is None:
        cls_logits = torch.zeros(len(pred), NUM_CLASSES)
    return simota_assign(
        pred,
        torch.zeros(len(pred)),
        cls_logits,
        centres,
        strides,
        torch.as_tensor(gt, dtype=torch.float32).reshape(-1, 4),
        torch.as_tensor(classes, dtype=torch.long),
    )


def test_only_candidates_inside_box_or_centre_region_become_foreground() -> None:
    centres, strides = grid_anchors()
    gt = [16.0, 16.0, 48.0, 48.0]
    # Every anchor predicts the gt exactly: only geometry decides who may learn it.
    pred = [gt] * len(centres)
    result = assign(pred, centres, strides, gt, [1])
    x, y = centres[:, 0], centres[:, 1]
    inside = (x > 16) & (x < 48) & (y > 16) & (y < 48)
    assert result.fg_mask.sum() == 10  # dynamic k = int(sum of ten IoUs of 1)
    assert not (result.fg_mask & ~inside).any()
    assert result.matched_gt.tolist() == [0] * 10
    torch.testing.assert_close(result.matched_iou, torch.ones(10))


def test_anchors_not_in_both_box_and_centre_region_lose_to_those_that_are() -> None:
    gt = [26.0, 0.0, 38.0, 64.0]  # a tall, thin pier: centre region (radius 20) and box differ
    in_both = [[32.0, 24.0], [32.0, 32.0], [32.0, 40.0]]
    centre_only = [[20.0, 32.0], [44.0, 32.0]]
    box_only = [[32.0, 4.0]]
    centres = torch.tensor(in_both + centre_only + box_only)
    # The anchors that are not in both predict perfectly but pay the 1e5 cost; the top-10 IoU
    # sum 3 * 1 + 3 * 0.3 gives k = 3.
    pred = [concentric_box(gt, 0.3)] * 3 + [gt] * 3
    result = assign(pred, centres, torch.full((6,), 8.0), gt, [0])
    assert result.fg_mask.tolist() == [True, True, True, False, False, False]


def test_dynamic_k_is_the_truncated_sum_of_the_top_ten_ious() -> None:
    gt = [0.0, 0.0, 64.0, 64.0]
    xs, ys = torch.tensor([20.0, 28.0, 36.0, 44.0]), torch.tensor([20.0, 28.0, 36.0])
    centres = torch.cartesian_prod(ys, xs)[:, [1, 0]]  # 12 anchors, all inside box and centre
    strides = torch.full((12,), 8.0)
    ious = [0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1, 0.05, 0.95, 0.02]
    result = assign([concentric_box(gt, v) for v in ious], centres, strides, gt, [2])
    expected_k = int(sum(sorted(ious, reverse=True)[:10]))
    assert expected_k == 5
    assert result.fg_mask.sum() == expected_k
    best = sorted(range(12), key=lambda i: -ious[i])[:expected_k]
    assert torch.nonzero(result.fg_mask).squeeze(1).tolist() == sorted(best)
    expected_iou = torch.tensor([ious[i] for i in sorted(best)])
    torch.testing.assert_close(result.matched_iou, expected_iou, atol=1e-5, rtol=0)


def test_dynamic_k_is_at_least_one() -> None:
    gt = [0.0, 0.0, 64.0, 64.0]
    centres = torch.tensor([[20.0, 20.0], [28.0, 28.0], [36.0, 36.0]])
    ious = [0.01, 0.03, 0.02]
    result = assign([concentric_box(gt, v) for v in ious], centres, torch.full((3,), 8.0), gt, [0])
    assert result.fg_mask.tolist() == [False, True, False]


@pytest.mark.parametrize("prediction_matches", [0, 1])
def test_contested_anchor_goes_to_the_cheaper_gt(prediction_matches: int) -> None:
    gts = [[0.0, 0.0, 40.0, 40.0], [24.0, 0.0, 64.0, 40.0]]
    centres = torch.tensor([[32.0, 20.0]])  # inside both boxes and both centre regions
    result = assign([gts[prediction_matches]], centres, torch.tensor([8.0]), gts, [1, 1])
    assert result.fg_mask.tolist() == [True]
    assert result.matched_gt.tolist() == [prediction_matches]
    torch.testing.assert_close(result.matched_iou, torch.tensor([1.0]))


def test_class_cost_decides_between_identical_boxes() -> None:
    gts = [[0.0, 0.0, 40.0, 40.0], [0.0, 0.0, 40.0, 40.0]]
    centres = torch.tensor([[20.0, 20.0]])
    cls_logits = torch.tensor([[-4.0, -4.0, 4.0]])  # confident it is class 2
    result = assign([gts[0]], centres, torch.tensor([8.0]), gts, [0, 2], cls_logits=cls_logits)
    assert result.matched_gt.tolist() == [1]


def test_no_gt_or_no_candidate_gives_no_foreground() -> None:
    centres, strides = grid_anchors()
    pred = [[0.0, 0.0, 8.0, 8.0]] * len(centres)
    empty = assign(pred, centres, strides, torch.zeros(0, 4), [])
    assert not empty.fg_mask.any() and len(empty.matched_gt) == 0 and len(empty.matched_iou) == 0
    far = assign(pred, centres, strides, [500.0, 500.0, 520.0, 520.0], [0])
    assert not far.fg_mask.any()


def test_matched_iou_is_the_prediction_iou_with_its_gt() -> None:
    generator = torch.Generator().manual_seed(0)
    centres, strides = grid_anchors()
    corners = torch.rand(len(centres), 2, generator=generator) * 40
    pred = torch.cat([corners, corners + 8 + torch.rand(len(centres), 2, generator=generator) * 24], 1)
    gts = torch.tensor([[4.0, 4.0, 30.0, 40.0], [30.0, 20.0, 60.0, 60.0]])
    result = assign(pred, centres, strides, gts, [0, 1])
    assert result.fg_mask.any()
    expected = pairwise_iou(gts, pred[result.fg_mask])[result.matched_gt, torch.arange(int(result.fg_mask.sum()))]
    torch.testing.assert_close(result.matched_iou, expected)


def test_class_cost_equals_summed_bce_of_sqrt_joint_probability() -> None:
    generator = torch.Generator().manual_seed(1)
    cls_logits = torch.randn(6, NUM_CLASSES, generator=generator) * 3
    obj_logits = torch.randn(6, generator=generator) * 3
    gt_classes = torch.tensor([2, 0, 2, 1])
    joint = (cls_logits.sigmoid() * obj_logits.sigmoid()[:, None]).sqrt()
    target = F.one_hot(gt_classes, NUM_CLASSES).float()
    reference = torch.stack(
        [F.binary_cross_entropy(joint, t.expand_as(joint), reduction="none").sum(1) for t in target]
    )
    torch.testing.assert_close(_class_cost(cls_logits, obj_logits, gt_classes), reference)

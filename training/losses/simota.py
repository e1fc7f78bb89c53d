"""SimOTA label assignment (Ge et al. 2021, YOLOX): which anchors learn which ground-truth box.

Per image and without gradients: candidates are anchors whose centre lies inside some gt box or
within ``center_radius`` strides of its centre; the cost of pairing gt g with candidate a is
    BCE(sqrt(sigmoid(cls) * sigmoid(obj)), one_hot(class_g)) + 3 * (-log IoU) + 1e5 * (a not both
    inside g's box and its centre region);
each gt takes its dynamic_k = max(1, int(sum of its top-10 candidate IoUs)) cheapest candidates,
and an anchor claimed by several gts goes to the one with the lowest cost.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from training.losses.iou import pairwise_iou

CENTER_RADIUS = 2.5
CANDIDATE_TOPK = 10
IOU_COST_WEIGHT = 3.0
OUTSIDE_COST = 1e5


class Assignment(NamedTuple):
    fg_mask: Tensor  # (A,) bool: anchors that learn a box
    matched_gt: Tensor  # (num_fg,) long: gt index of each fg anchor, in anchor order
    matched_iou: Tensor  # (num_fg,) IoU of each fg anchor's prediction with its gt


def candidate_masks(
    anchor_centres: Tensor, anchor_strides: Tensor, gt_boxes: Tensor, center_radius: float
) -> tuple[Tensor, Tensor]:
    """(G, A) masks: centre strictly inside the gt box; centre within the gt's centre region."""
    x, y = anchor_centres[None, :, 0], anchor_centres[None, :, 1]
    in_box = (
        (x > gt_boxes[:, 0:1]) & (x < gt_boxes[:, 2:3]) & (y > gt_boxes[:, 1:2]) & (y < gt_boxes[:, 3:4])
    )
    gt_cx = 0.5 * (gt_boxes[:, 0:1] + gt_boxes[:, 2:3])
    gt_cy = 0.5 * (gt_boxes[:, 1:2] + gt_boxes[:, 3:4])
    radius = center_radius * anchor_strides[None, :]
    in_centre = ((x - gt_cx).abs() < radius) & ((y - gt_cy).abs() < radius)
    return in_box, in_centre


def _class_cost(cls_logits: Tensor, obj_logits: Tensor, gt_classes: Tensor) -> Tensor:
    """(G, C) summed BCE of p = sqrt(sigmoid(cls) * sigmoid(obj)) against each gt's one-hot class.

    Written out (logs clamped at -100 like torch's BCE) because F.binary_cross_entropy refuses
    to run under autocast, and split as sum_c -log(1 - p_c) plus the gt-class correction so the
    (G, C, nc) tensor is never built.
    """
    p = (torch.sigmoid(cls_logits) * torch.sigmoid(obj_logits)[:, None]).sqrt()  # (C, nc)
    log_p = torch.log(p).clamp(min=-100)
    log_not_p = torch.log1p(-p).clamp(min=-100)
    all_negative = -log_not_p.sum(dim=1)  # (C,)
    return all_negative[None] + (log_not_p - log_p).T[gt_classes]


@torch.no_grad()
def simota_assign(
    pred_boxes: Tensor,
    obj_logits: Tensor,
    cls_logits: Tensor,
    anchor_centres: Tensor,
    anchor_strides: Tensor,
    gt_boxes: Tensor,
    gt_classes: Tensor,
    *,
    center_radius: float = CENTER_RADIUS,
    candidate_topk: int = CANDIDATE_TOPK,
) -> Assignment:
    """Assign one image's A anchors (pred_boxes (A, 4) xyxy, obj (A,), cls (A, nc) logits) to its
    G gt boxes (G, 4) xyxy with classes (G,)."""
    num_anchors = len(cls_logits)
    fg_mask = torch.zeros(num_anchors, dtype=torch.bool, device=pred_boxes.device)
    none = Assignment(fg_mask, torch.zeros(0, dtype=torch.long, device=fg_mask.device), pred_boxes.new_zeros(0))
    if len(gt_boxes) == 0:
        return none
    in_box, in_centre = candidate_masks(anchor_centres, anchor_strides, gt_boxes, center_radius)
    candidates = (in_box | in_centre).any(dim=0)
    if not candidates.any():
        return none
    candidate_index = torch.nonzero(candidates).squeeze(1)
    box_and_centre = (in_box & in_centre)[:, candidates]  # (G, C)

    ious = pairwise_iou(gt_boxes.float(), pred_boxes[candidates].float())  # (G, C)
    cls_cost = _class_cost(cls_logits[candidates].float(), obj_logits[candidates].float(), gt_classes.long())
    cost = cls_cost + IOU_COST_WEIGHT * -torch.log(ious + 1e-8) + OUTSIDE_COST * (~box_and_centre).float()

    # Dynamic k: each gt takes as many anchors as its top candidate IoUs add up to (at least 1).
    top_ious = ious.topk(min(candidate_topk, ious.shape[1]), dim=1).values
    dynamic_k = top_ious.sum(dim=1).int().clamp(min=1)  # (G,), never above the candidate count
    cheapest = cost.topk(int(dynamic_k.max()), dim=1, largest=False).indices  # (G, k_max)
    take = torch.arange(cheapest.shape[1], device=cost.device)[None] < dynamic_k[:, None]
    matching = torch.zeros_like(cost, dtype=torch.bool)
    matching.scatter_(1, cheapest, take)

    # An anchor claimed by several gts keeps only its cheapest one.
    contested = matching.sum(dim=0) > 1
    if contested.any():
        cheapest_gt = cost[:, contested].argmin(dim=0)
        matching[:, contested] = F.one_hot(cheapest_gt, len(gt_boxes)).T.bool()

    matched = matching.any(dim=0)
    matched_gt = matching[:, matched].float().argmax(dim=0)
    fg_mask[candidate_index[matched]] = True
    matched_iou = ious[:, matched].gather(0, matched_gt[None]).squeeze(0)
    return Assignment(fg_mask, matched_gt, matched_iou)

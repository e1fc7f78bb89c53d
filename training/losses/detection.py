"""The YOLOX detection loss over SimOTA's assignment, returned term by term so that the
multi-task weighting (multitask.py) can weight box, objectness and class separately.

Every term is a sum over anchors divided by the batch's number of foreground anchors (at least
1), as in YOLOX:
- box: 1 - IoU^2 (YOLOX's default "iou") or 1 - GIoU on foreground anchors. IoU^2 is the
  default because SimOTA only picks anchors whose boxes already overlap their gt (its cost has
  3 * -log IoU), where GIoU's extra gradient for disjoint boxes buys nothing;
- obj: BCE of the objectness logit on all anchors, target 1 on foreground, 0 elsewhere;
- cls: BCE of the class logits on foreground, target one-hot x the assigned IoU;
- l1: L1 between the raw offsets (dx, dy, log_w, log_h) and those the gt implies, only when
  ``use_l1`` (YOLOX turns it on for the last 15 epochs, with the strong augmentation off).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from training.decode import STRIDES, decode_outputs
from training.losses.iou import box_giou, box_iou
from training.losses.simota import CANDIDATE_TOPK, CENTER_RADIUS, simota_assign

BoxLossKind = Literal["iou", "giou"]


class DetectionLossTerms(NamedTuple):
    box: Tensor
    obj: Tensor
    cls: Tensor
    l1: Tensor
    num_fg: int

    def subtasks(self) -> dict[str, Tensor]:
        """The paper's three detection sub-tasks; L1 is box regression, so it joins the box term."""
        return {"box": self.box + self.l1, "obj": self.obj, "cls": self.cls}


def check_targets(gt_boxes: Tensor, gt_classes: Tensor, num_classes: int, image: int) -> None:
    """Refuse boxes that would poison the assignment (NaN, inverted, unknown class) by name."""
    if gt_boxes.ndim != 2 or gt_boxes.shape[1] != 4 or gt_classes.shape != (len(gt_boxes),):
        raise ValueError(
            f"image {image}: gt boxes have shape {tuple(gt_boxes.shape)} and classes "
            f"{tuple(gt_classes.shape)}, expected (G, 4) xyxy and (G,)"
        )
    bad = ~torch.isfinite(gt_boxes).all(dim=1) | (gt_classes < 0) | (gt_classes >= num_classes)
    bad |= (gt_boxes[:, 2] <= gt_boxes[:, 0]) | (gt_boxes[:, 3] <= gt_boxes[:, 1])
    if bad.any():
        index = int(torch.nonzero(bad)[0])
        raise ValueError(
            f"image {image}, gt box {index}: {gt_boxes[index].tolist()} class {int(gt_classes[index])} "
            f"is not a finite x1 < x2, y1 < y2 box of a class in [0, {num_classes}); drop empty or "
            f"unlabelled boxes in the data pipeline"
        )


class YoloxLoss(nn.Module):
    """YOLOX loss terms for the head's raw levels and per-image gt (boxes xyxy input pixels, classes)."""

    def __init__(
        self,
        num_classes: int,
        strides: Sequence[int] = STRIDES,
        *,
        box_loss: BoxLossKind = "iou",
        use_l1: bool = False,
        center_radius: float = CENTER_RADIUS,
        candidate_topk: int = CANDIDATE_TOPK,
    ) -> None:
        super().__init__()
        if box_loss not in ("iou", "giou"):
            raise ValueError(f"box_loss is {box_loss!r}, expected 'iou' (1 - IoU^2) or 'giou' (1 - GIoU)")
        self.num_classes = num_classes
        self.strides = tuple(strides)
        self.box_loss = box_loss
        self.use_l1 = use_l1
        self.center_radius = center_radius
        self.candidate_topk = candidate_topk

    def forward(
        self, levels: Sequence[Tensor], gt_boxes: Sequence[Tensor], gt_classes: Sequence[Tensor]
    ) -> DetectionLossTerms:
        # Losses in float32 whatever the autocast dtype of the head: exp() overflows in half.
        decoded = decode_outputs([level.float() for level in levels], self.strides)
        batch = decoded.boxes_xyxy.shape[0]
        if decoded.cls_logits.shape[-1] != self.num_classes:
            raise ValueError(
                f"the head gives {decoded.cls_logits.shape[-1]} class channels, the loss was built for "
                f"{self.num_classes}"
            )
        if len(gt_boxes) != batch or len(gt_classes) != batch:
            raise ValueError(f"got gt for {len(gt_boxes)} / {len(gt_classes)} images, the batch has {batch}")

        fg_masks, box_targets, cls_targets = [], [], []
        for image in range(batch):
            boxes = gt_boxes[image].to(decoded.boxes_xyxy)
            classes = gt_classes[image].to(decoded.boxes_xyxy.device).long()
            check_targets(boxes, classes, self.num_classes, image)
            assignment = simota_assign(
                decoded.boxes_xyxy[image].detach(),
                decoded.obj_logits[image].detach(),
                decoded.cls_logits[image].detach(),
                decoded.anchor_centres,
                decoded.anchor_strides,
                boxes,
                classes,
                center_radius=self.center_radius,
                candidate_topk=self.candidate_topk,
            )
            fg_masks.append(assignment.fg_mask)
            box_targets.append(boxes[assignment.matched_gt])
            one_hot = F.one_hot(classes[assignment.matched_gt], self.num_classes).float()
            cls_targets.append(one_hot * assignment.matched_iou[:, None])

        fg = torch.stack(fg_masks)  # (B, A)
        box_target = torch.cat(box_targets)
        num_fg = int(fg.sum())
        normaliser = max(num_fg, 1)

        pred_boxes = decoded.boxes_xyxy[fg]
        if self.box_loss == "iou":
            box = (1 - box_iou(pred_boxes, box_target) ** 2).sum() / normaliser
        else:
            box = (1 - box_giou(pred_boxes, box_target)).sum() / normaliser
        obj = F.binary_cross_entropy_with_logits(decoded.obj_logits, fg.float(), reduction="sum") / normaliser
        cls = F.binary_cross_entropy_with_logits(
            decoded.cls_logits[fg], torch.cat(cls_targets), reduction="sum"
        ) / normaliser
        l1 = decoded.raw_regression.new_zeros(())
        if self.use_l1:
            anchors = fg.nonzero()[:, 1]
            target = l1_targets(box_target, decoded.anchor_centres[anchors], decoded.anchor_strides[anchors])
            l1 = F.l1_loss(decoded.raw_regression[fg], target, reduction="sum") / normaliser
        return DetectionLossTerms(box, obj, cls, l1, num_fg)


def l1_targets(gt_boxes: Tensor, anchor_centres: Tensor, anchor_strides: Tensor) -> Tensor:
    """The raw (dx, dy, log_w, log_h) that decode_outputs turns into exactly ``gt_boxes``."""
    stride = anchor_strides[:, None]
    grid = anchor_centres / stride - 0.5
    centre = 0.5 * (gt_boxes[:, :2] + gt_boxes[:, 2:])
    size = gt_boxes[:, 2:] - gt_boxes[:, :2]
    return torch.cat([centre / stride - grid, torch.log(size / stride + 1e-8)], dim=1)

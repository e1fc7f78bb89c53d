"""The one decoding of the YOLOX head's raw maps into boxes: used by the loss, by evaluation and
inside the ONNX export, so training and the vessel read the head identically.

Per level (B, 5 + nc, H/s, W/s), channels [dx, dy, log_w, log_h, obj, cls_0 .. cls_nc-1]:
cx = (dx + grid_x) * s, cy = (dy + grid_y) * s, w = exp(log_w) * s, h = exp(log_h) * s, in input
pixels. Anchors are ordered level by level (strides ascending), then row-major within a level.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

STRIDES: tuple[int, ...] = (8, 16, 32)


class DecodedOutputs(NamedTuple):
    boxes_xyxy: Tensor  # (B, A, 4) input pixels
    obj_logits: Tensor  # (B, A)
    cls_logits: Tensor  # (B, A, nc)
    anchor_centres: Tensor  # (A, 2) x, y of each grid cell's centre, input pixels (SimOTA)
    anchor_strides: Tensor  # (A,)
    raw_regression: Tensor  # (B, A, 4) dx, dy, log_w, log_h as the head gave them (L1 loss)


def decode_outputs(levels: Sequence[Tensor], strides: Sequence[int] = STRIDES) -> DecodedOutputs:
    """Decode the head's levels; any input size, no data-dependent branching (ONNX-exportable)."""
    if len(levels) != len(strides):
        raise ValueError(f"got {len(levels)} detection levels but {len(strides)} strides {tuple(strides)}")
    channels = {int(level.shape[1]) for level in levels}
    if len(channels) != 1 or min(channels) < 6:
        raise ValueError(
            f"detection levels have channels {sorted(channels)}; expected one count 5 + num_classes "
            f"(dx, dy, log_w, log_h, obj, classes) shared by all levels"
        )
    flat, centres, anchor_strides = [], [], []
    for level, stride in zip(levels, strides):
        height, width = level.shape[-2:]
        rows = torch.arange(height, device=level.device, dtype=level.dtype)
        cols = torch.arange(width, device=level.device, dtype=level.dtype)
        grid_y, grid_x = torch.meshgrid(rows, cols, indexing="ij")
        grid = torch.stack([grid_x, grid_y], dim=-1).reshape(-1, 2)  # (H*W, 2), row-major
        flat.append(level.flatten(2).transpose(1, 2))  # (B, H*W, C)
        centres.append((grid + 0.5) * stride)
        anchor_strides.append(torch.full_like(grid[:, 0], float(stride)))
    raw = torch.cat(flat, dim=1)
    anchor_centres = torch.cat(centres)
    strides_per_anchor = torch.cat(anchor_strides)
    scale = strides_per_anchor[None, :, None]
    centre_xy = raw[..., 0:2] * scale + (anchor_centres - 0.5 * scale)  # (dx + grid) * s
    half_wh = 0.5 * torch.exp(raw[..., 2:4]) * scale
    boxes = torch.cat([centre_xy - half_wh, centre_xy + half_wh], dim=-1)
    return DecodedOutputs(boxes, raw[..., 4], raw[..., 5:], anchor_centres, strides_per_anchor, raw[..., 0:4])

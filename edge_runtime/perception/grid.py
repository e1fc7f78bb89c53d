"""The drivable-area grid: what the boat may drive on, as cells on the water plane (body frame).

Each cell is sampled at ``samples x samples`` points on the water surface; each point is
projected into the camera (``CameraGeometry``) and through the letterbox into the segmentation
map. That lookup depends only on the calibration and the sizes, so ``GridLookup`` computes it once
and a frame costs one gather and a few reductions (no per-cell Python).

A cell is
- OCCUPIED if any of its samples shows something other than the drivable class (a hull, the
  shore, and what hides behind them: the camera cannot tell that water beyond is free), if a
  detection stands on it, or if radar returns above the water fall in it (a return counts only with
  at least ``min_cluster_points`` returns in its 3 x 3 cell neighbourhood: lone returns are noise);
- FREE if every sample the camera sees is drivable water;
- UNKNOWN if the camera sees none of its samples (outside the field of view, below the bottom
  row, in the letterbox padding, beyond the horizon) and no radar return or detection marks it.
Without a camera (lost), only radar returns mark cells; everything else is UNKNOWN.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from edge_runtime.interfaces.messages import FREE, OCCUPIED, UNKNOWN, Detection, GridMsg, TimeStamp
from edge_runtime.perception.fusion import RadarScene
from edge_runtime.perception.geometry import CameraGeometry
from edge_runtime.preprocess.letterbox import LetterboxTransform

MAX_CELLS_PER_AXIS = 0xFFFF


@dataclass(frozen=True)
class GridSpec:
    """Cells of ``cell_m`` covering ``0..ahead_m`` forward and ``-side_m..side_m`` to the sides."""

    cell_m: float = 0.5
    ahead_m: float = 100.0
    side_m: float = 50.0
    samples: int = 2  # per cell and axis
    min_cluster_points: int = 2

    def __post_init__(self) -> None:
        if not (self.cell_m > 0 and self.ahead_m > 0 and self.side_m > 0):
            raise ValueError(f"grid cell_m, ahead_m and side_m must be positive, got {self}")
        if max(self.rows, self.cols) > MAX_CELLS_PER_AXIS:
            raise ValueError(f"grid of {self.rows}x{self.cols} cells is too large: at most {MAX_CELLS_PER_AXIS} a side")
        if self.samples < 1 or self.min_cluster_points < 1:
            raise ValueError(f"grid samples and min_cluster_points must be >= 1, got {self}")

    @property
    def rows(self) -> int:
        return max(1, round(self.ahead_m / self.cell_m))

    @property
    def cols(self) -> int:
        return max(1, round(2 * self.side_m / self.cell_m))

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the cells, metres."""
        return 0.0, self.rows * self.cell_m, -self.cols * self.cell_m / 2, self.cols * self.cell_m / 2

    def cell_index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rows, cols, inside) of body points; rows/cols valid only where ``inside``."""
        x_min, _, y_min, _ = self.extent
        with np.errstate(invalid="ignore"):
            rows = np.floor((np.asarray(x) - x_min) / self.cell_m)
            cols = np.floor((np.asarray(y) - y_min) / self.cell_m)
            inside = (rows >= 0) & (rows < self.rows) & (cols >= 0) & (cols < self.cols)
        return np.where(inside, rows, 0).astype(np.intp), np.where(inside, cols, 0).astype(np.intp), inside

    def message(self, seq: int, stamp: TimeStamp, cells: np.ndarray) -> GridMsg:
        x_min, x_max, y_min, y_max = self.extent
        return GridMsg(seq, stamp, self.cell_m, x_min, x_max, y_min, y_max, cells)


class GridLookup:
    """Cell samples -> flat index into the (H, W) segmentation map, -1 where the camera sees none."""

    def __init__(self, spec: GridSpec, geometry: CameraGeometry, transform: LetterboxTransform) -> None:
        if transform.src_size != geometry.image_size:
            raise ValueError(
                f"letterbox source {transform.src_size} differs from the camera's image size {geometry.image_size}"
            )
        self.spec, self.transform = spec, transform
        k = spec.samples
        offsets = (np.arange(k) + 0.5) / k
        x_min, _, y_min, _ = spec.extent
        x = x_min + (np.arange(spec.rows)[:, None] + offsets[None, :]) * spec.cell_m  # (rows, k)
        y = y_min + (np.arange(spec.cols)[:, None] + offsets[None, :]) * spec.cell_m  # (cols, k)
        xs = np.broadcast_to(x[:, None, :, None], (spec.rows, spec.cols, k, k))
        ys = np.broadcast_to(y[None, :, None, :], (spec.rows, spec.cols, k, k))
        uv = geometry.body_to_pixels(xs, ys).reshape(-1, 2)
        width, height = geometry.image_size
        with np.errstate(invalid="ignore"):
            seen = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
        dst = transform.points_to(np.where(seen[:, None], uv, 0.0))
        dst_w, dst_h = transform.dst_size
        px = np.clip(np.floor(dst[:, 0]).astype(np.int64), 0, dst_w - 1)
        py = np.clip(np.floor(dst[:, 1]).astype(np.int64), 0, dst_h - 1)
        self.index = np.where(seen, py * dst_w + px, -1).reshape(spec.rows * spec.cols, k * k)
        self.seen = self.index >= 0
        self.any_seen = self.seen.any(axis=1)

    def camera_cells(self, seg_map: np.ndarray, drivable_index: int) -> np.ndarray:
        """(rows, cols) uint8 from the segmentation alone."""
        dst_w, dst_h = self.transform.dst_size
        if seg_map.shape != (dst_h, dst_w):
            raise ValueError(f"segmentation map has shape {seg_map.shape}, the grid lookup expects ({dst_h}, {dst_w})")
        drivable = seg_map.reshape(-1)[np.maximum(self.index, 0)] == drivable_index
        all_drivable = (drivable | ~self.seen).all(axis=1)
        cells = np.where(self.any_seen, np.where(all_drivable, FREE, OCCUPIED), UNKNOWN).astype(np.uint8)
        return cells.reshape(self.spec.rows, self.spec.cols)


def unknown_cells(spec: GridSpec) -> np.ndarray:
    return np.full((spec.rows, spec.cols), UNKNOWN, np.uint8)


def mark_radar(cells: np.ndarray, spec: GridSpec, scene: RadarScene) -> int:
    """Mark cells holding supported above-water returns OCCUPIED; returns how many were marked."""
    body = scene.body[scene.above_water]
    rows, cols, inside = spec.cell_index(body[:, 0], body[:, 1])
    if not inside.any():
        return 0
    counts = np.zeros(cells.shape, np.float32)
    np.add.at(counts, (rows[inside], cols[inside]), 1.0)
    support = cv2.boxFilter(counts, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
    hit = (counts > 0) & (support >= spec.min_cluster_points - 0.5)
    cells[hit] = OCCUPIED
    return int(hit.sum())


def mark_detections(cells: np.ndarray, spec: GridSpec, geometry: CameraGeometry,
                    detections: Sequence[Detection]) -> int:
    """Each placed detection occupies a square as wide as its box at its range (at least one cell)."""
    marked = 0
    for det in detections:
        if det.position_body_m is None or det.range_m is None:
            continue
        x, y = det.position_body_m
        width_m = (det.box_xyxy[2] - det.box_xyxy[0]) / geometry.focal_px * math.hypot(x, y)
        half = max(width_m / 2.0, spec.cell_m / 2.0)
        x_min, _, y_min, _ = spec.extent
        r_lo = max(0, math.floor((x - half - x_min) / spec.cell_m))
        r_hi = min(spec.rows, math.floor((x + half - x_min) / spec.cell_m) + 1)
        c_lo = max(0, math.floor((y - half - y_min) / spec.cell_m))
        c_hi = min(spec.cols, math.floor((y + half - y_min) / spec.cell_m) + 1)
        if r_lo < r_hi and c_lo < c_hi:
            cells[r_lo:r_hi, c_lo:c_hi] = OCCUPIED
            marked += 1
    return marked

"""OBSTACLE_DISTANCE sectors from one perception frame: pure numpy, no I/O.

This is the code that decides whether the autopilot thinks water is clear, so every rule errs toward
"not clear":
- a sector's reading is the nearest occupied grid cell or fused obstacle along its bearings;
- ``max_distance + 1`` ("observed clear") only when every grid cell the sector's rays cross, from the
  blind zone (``min_distance``) out to ``max_distance``, was seen as free water in this frame, and the
  grid reaches that far along the whole sector;
- anything else (a cell not seen, the grid ending short of the maximum range) is ``UINT16_MAX``,
  "not observed";
- a frame older than the staleness limit yields no reading at all (the caller stops sending, so the
  autopilot's own timeout fires).

Angles are body-frame bearings: 0 = forward, positive clockwise (right), as ``DetectionsMsg`` and the
grid use (x forward, y right). Sector ``j`` spans ``[start + j*inc, start + (j+1)*inc)`` with
``start = yaw - hfov/2``; ArduPilot places reading ``j`` at ``j*increment_f + angle_offset``, so
``angle_offset`` is the centre of sector 0.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from edge_runtime.interfaces.messages import Detection

MAX_SECTORS = 72  # OBSTACLE_DISTANCE carries exactly 72 distances
UINT16_MAX = 65535  # "not observed"
CELL_UNKNOWN, CELL_FREE, CELL_OCCUPIED = 0, 1, 2  # GridMsg cell states, in messages.CELL_NAMES order


class GridLike(Protocol):
    """What the sector logic reads of a ``messages.GridMsg``: body-frame extent and the cells."""

    cell_m: float
    x_min: float
    x_max: float
    y_min: float
    y_max: float

    def to_array(self) -> np.ndarray: ...  # (rows along x, cols along y) uint8, row 0 nearest x


@dataclass(frozen=True)
class SectorLayout:
    """How the sectors fan out over the sensor's field of view, and the range it reports."""

    hfov_deg: float
    yaw_deg: float = 0.0
    sectors: int = MAX_SECTORS
    min_distance_m: float = 0.0
    max_distance_m: float = 100.0

    def __post_init__(self) -> None:
        if not 1 <= self.sectors <= MAX_SECTORS:
            raise ValueError(f"sectors must be 1..{MAX_SECTORS}, got {self.sectors}")
        if not 0.0 < self.hfov_deg <= 360.0:
            raise ValueError(f"hfov_deg must be in (0, 360], got {self.hfov_deg}")
        if not 0.0 <= self.min_distance_m < self.max_distance_m:
            raise ValueError(
                f"need 0 <= min_distance_m < max_distance_m, got {self.min_distance_m} and {self.max_distance_m}"
            )
        if self.max_distance_cm + 1 >= UINT16_MAX:
            raise ValueError(
                f"max_distance_m {self.max_distance_m} is too far: max_distance + 1 must stay below "
                f"{UINT16_MAX} cm (the 'not observed' value), so at most {(UINT16_MAX - 2) / 100:.2f} m"
            )

    @property
    def increment_deg(self) -> float:
        return self.hfov_deg / self.sectors

    @property
    def start_deg(self) -> float:
        """Left edge of sector 0."""
        return self.yaw_deg - self.hfov_deg / 2.0

    @property
    def angle_offset_deg(self) -> float:
        """Centre of sector 0, where ArduPilot places reading 0."""
        return self.start_deg + self.increment_deg / 2.0

    @property
    def min_distance_cm(self) -> int:
        return max(1, math.ceil(self.min_distance_m * 100.0))  # 0 means "no reading" to ArduPilot

    @property
    def max_distance_cm(self) -> int:
        return math.floor(self.max_distance_m * 100.0)

    def sector_of(self, bearing_deg: np.ndarray) -> np.ndarray:
        """Sector index of each bearing, -1 outside the fan (bearings wrap at +-180)."""
        relative = (np.asarray(bearing_deg, np.float64) - self.start_deg) % 360.0
        index = np.floor(relative / self.increment_deg).astype(np.int64)
        return np.where(index < self.sectors, index, -1)


@dataclass(frozen=True)
class SectorReading:
    """The fields of one OBSTACLE_DISTANCE message."""

    distances_cm: np.ndarray  # (72,) uint16
    increment_f: float
    angle_offset: float
    min_distance_cm: int
    max_distance_cm: int


@dataclass(frozen=True)
class _SectorCells:
    """For one grid geometry: the cells touching each sector, sorted by sector."""

    cell_index: np.ndarray  # (M,) flat index into the grid
    cell_range_m: np.ndarray  # (M,) distance of the cell's nearest point (no farther than any ray entering it)
    sector_starts: np.ndarray  # (sectors,) offsets of each sector's run in the arrays above
    reaches_max: np.ndarray  # (sectors,) bool: the grid covers the whole sector out to max range


def _wrap_deg(angle: np.ndarray) -> np.ndarray:
    return (angle + 180.0) % 360.0 - 180.0


def _sector_cells(layout: SectorLayout, geometry: tuple[float, float, float, int, int]) -> _SectorCells:
    """Every cell that touches each sector's wedge between min and max range.

    Exact geometry, not ray sampling: a sampled ray can slip past the corner of a cell it crosses,
    and that cell could be the unseen one. The test (angular extent and distance extent overlap) is a
    slight superset of the true intersection near the range limits, which only makes readings nearer
    or less often clear."""
    cell_m, x_min, y_min, rows, cols = geometry
    x0 = x_min + np.arange(rows)[:, None] * cell_m + np.zeros((1, cols))
    y0 = y_min + np.arange(cols)[None, :] * cell_m + np.zeros((rows, 1))
    x0, y0 = x0.ravel(), y0.ravel()
    corners_x = np.stack([x0, x0 + cell_m, x0, x0 + cell_m])
    corners_y = np.stack([y0, y0, y0 + cell_m, y0 + cell_m])
    near = np.hypot(np.clip(0.0, x0, x0 + cell_m), np.clip(0.0, y0, y0 + cell_m))
    far = np.hypot(corners_x, corners_y).max(axis=0)
    holds_origin = near == 0.0
    centre = np.degrees(np.arctan2(y0 + cell_m / 2, x0 + cell_m / 2))
    spread = _wrap_deg(np.degrees(np.arctan2(corners_y, corners_x)) - centre)  # < 180 wide: no wrap
    low, high = spread.min(axis=0), spread.max(axis=0)
    in_range = (near <= layout.max_distance_m) & (far >= layout.min_distance_m)
    half = layout.increment_deg / 2.0
    x_max, y_max = x_min + rows * cell_m, y_min + cols * cell_m
    starts, indices, reaches = [], [], []
    offset = 0
    for sector in range(layout.sectors):
        middle = layout.angle_offset_deg + sector * layout.increment_deg
        delta = _wrap_deg(centre - middle)
        touches = in_range & (holds_origin | ((delta + low <= half) & (delta + high >= -half)))
        flat = np.flatnonzero(touches)
        starts.append(offset)
        indices.append(flat)
        offset += len(flat)
        # the wedge is inside the (convex) grid rectangle when its arc and inner corners are
        arc = np.radians(middle + np.linspace(-half, half, 65))
        edge_x = np.concatenate([layout.max_distance_m * np.cos(arc), layout.min_distance_m * np.cos(arc[[0, -1]])])
        edge_y = np.concatenate([layout.max_distance_m * np.sin(arc), layout.min_distance_m * np.sin(arc[[0, -1]])])
        eps = 1e-6
        reaches.append(bool(
            ((edge_x >= x_min - eps) & (edge_x <= x_max + eps) & (edge_y >= y_min - eps) & (edge_y <= y_max + eps)).all()
        ))
    index = np.concatenate(indices)
    return _SectorCells(index, np.maximum(near[index], layout.min_distance_m), np.asarray(starts, np.int64),
                        np.asarray(reaches))


class SectorMapper:
    """Turns grids and obstacle points into readings; the per-geometry lookup is built once and reused."""

    def __init__(self, layout: SectorLayout) -> None:
        self.layout = layout
        self._cells: dict[tuple[float, float, float, int, int], _SectorCells] = {}

    def reading(self, grid: GridLike | None, obstacles_xy: np.ndarray | None = None) -> SectorReading:
        """The OBSTACLE_DISTANCE fields for one frame (grid None = camera lost: only obstacle points)."""
        layout = self.layout
        nearest = np.full(layout.sectors, np.inf)
        clear = np.zeros(layout.sectors, bool)
        if grid is not None:
            nearest, clear = self._from_grid(grid)
        if obstacles_xy is not None and len(obstacles_xy):
            nearest = np.minimum(nearest, self._from_points(np.asarray(obstacles_xy, np.float64).reshape(-1, 2)))
        distances = np.full(MAX_SECTORS, UINT16_MAX, np.uint16)
        seen = np.isfinite(nearest)
        cm = np.clip(np.floor(nearest[seen] * 100.0 + 1e-6), layout.min_distance_cm, layout.max_distance_cm)  # floor: nearer
        distances[: layout.sectors][seen] = cm.astype(np.uint16)
        distances[: layout.sectors][~seen & clear] = layout.max_distance_cm + 1
        return SectorReading(
            distances, layout.increment_deg, layout.angle_offset_deg, layout.min_distance_cm, layout.max_distance_cm,
        )

    def _from_grid(self, grid: GridLike) -> tuple[np.ndarray, np.ndarray]:
        cells = np.ascontiguousarray(grid.to_array(), np.uint8)
        rows, cols = cells.shape
        geometry = (float(grid.cell_m), float(grid.x_min), float(grid.y_min), rows, cols)
        lookup = self._cells.get(geometry)
        if lookup is None:
            lookup = self._cells[geometry] = _sector_cells(self.layout, geometry)
        states = cells.ravel()[lookup.cell_index]
        occupied_range = np.where(states == CELL_OCCUPIED, lookup.cell_range_m, np.inf)
        nearest = np.minimum.reduceat(occupied_range, lookup.sector_starts)
        all_free = np.logical_and.reduceat(states == CELL_FREE, lookup.sector_starts)
        return nearest, all_free & lookup.reaches_max

    def _from_points(self, xy: np.ndarray) -> np.ndarray:
        """Nearest fused obstacle per sector; one nearer than the blind zone reads as min_distance."""
        nearest = np.full(self.layout.sectors, np.inf)
        valid = np.isfinite(xy).all(axis=1)
        xy = xy[valid]
        ranges = np.hypot(xy[:, 0], xy[:, 1])
        sectors = self.layout.sector_of(np.degrees(np.arctan2(xy[:, 1], xy[:, 0])))
        keep = (sectors >= 0) & (ranges <= self.layout.max_distance_m)
        np.minimum.at(nearest, sectors[keep], ranges[keep])
        return nearest


def detection_positions(detections: Iterable[Detection]) -> np.ndarray:
    """Body-frame (x, y) of every detection with a range (radar or water plane); (N, 2). Those
    without one are left out here; their boxes are occupied cells of the grid."""
    points = [d.position_body_m for d in detections if d.position_body_m is not None]
    return np.asarray(points, np.float64).reshape(-1, 2)


def is_fresh(capture_mono_ns: int, now_mono_ns: int, stale_ms: float) -> bool:
    """Data may feed the autopilot only while younger than the limit (age from capture, not publication)."""
    return now_mono_ns - capture_mono_ns <= stale_ms * 1e6

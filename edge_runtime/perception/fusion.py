"""Radar meets detections: each box gets the radar returns inside it and, from a robust cluster of
them, a range, bearing, radial velocity, elevation and body-frame position.

A box holds more than its object: sea clutter, mirror ghosts under the surface, the shore behind,
false alarms. A mean of that is a distance to nothing. So, per box:

1. keep returns that project into the box and stand at least ``min_height_m`` above the water
   (clutter lies on the surface, multipath ghosts below it);
2. find the densest range mode: the return whose ``+-range_gate_m`` window holds the most returns
   (ties go to the nearest: the nearer obstacle is the one the boat would hit);
3. re-centre the window on the median of that mode; a cluster of fewer than
   ``min_cluster_points`` returns is isolated noise, not an object;
4. the cluster's median body x and y give the position (range = its horizontal distance, bearing =
   its direction), median doppler the radial velocity, median elevation the elevation.

Without a cluster, the water plane gives the range: the box's bottom edge is the object's
waterline, and the ray through its centre meets the water at the object (``range_source
"water_plane"``, reliable near, poor towards the horizon, capped at ``max_water_plane_m``).
Otherwise ``"none"``: the object is reported with no position rather than a guessed one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from edge_runtime.interfaces.messages import Detection
from edge_runtime.perception.geometry import CameraGeometry
from edge_runtime.preprocess.projection import radar_pixels
from edge_runtime.waterscenes.schema import RadarPoints


@dataclass(frozen=True)
class FusionConfig:
    min_height_m: float = 0.2  # returns lower than this above the water are surface clutter or ghosts
    range_gate_m: float = 2.5  # half-width of a cluster's range window
    min_cluster_points: int = 2  # a lone return is noise
    max_water_plane_m: float = 150.0  # beyond this a water-plane range is too coarse to report

    def __post_init__(self) -> None:
        if not (math.isfinite(self.min_height_m) and self.range_gate_m > 0 and self.max_water_plane_m > 0):
            raise ValueError(f"fusion settings must be finite with positive gate and range: {self}")
        if self.min_cluster_points < 1:
            raise ValueError(f"min_cluster_points must be >= 1, got {self.min_cluster_points}")


@dataclass(frozen=True)
class RadarScene:
    """One window's radar returns placed once per frame, for fusion and the grid alike."""

    uv: np.ndarray  # (N, 2) original image pixels, NaN where none
    body: np.ndarray  # (N, 3) body frame (x forward, y right, z down)
    doppler: np.ndarray  # (N,)
    elevation: np.ndarray  # (N,)
    above_water: np.ndarray  # (N,) bool: finite and at least min_height_m above the water

    @classmethod
    def build(cls, points: RadarPoints, geometry: CameraGeometry, config: FusionConfig) -> "RadarScene":
        xyz = np.stack([points["x"], points["y"], points["z"]], axis=1)
        body = geometry.radar_to_body(xyz)
        with np.errstate(invalid="ignore"):
            above = np.isfinite(body).all(axis=1) & (-body[:, 2] >= config.min_height_m)
        return cls(radar_pixels(points, geometry.calibration), body, points["doppler"].copy(),
                   points["elevation"].copy(), above)

    def __len__(self) -> int:
        return len(self.body)


@dataclass(frozen=True)
class Cluster:
    members: np.ndarray  # indices into the RadarScene
    position: tuple[float, float]  # body (x, y)


def densest_cluster(ranges: np.ndarray, gate_m: float, min_points: int) -> np.ndarray | None:
    """Indices of the returns of the densest range mode (see the module docstring), or None."""
    if len(ranges) < min_points:
        return None
    order = np.argsort(ranges, kind="stable")
    ordered = ranges[order]
    counts = np.searchsorted(ordered, ordered + gate_m, "right") - np.searchsorted(ordered, ordered - gate_m, "left")
    centre = ordered[int(np.argmax(counts))]  # first maximum = nearest among equals
    mode = ordered[np.abs(ordered - centre) <= gate_m]
    centre = float(np.median(mode))
    members = order[np.abs(ordered - centre) <= gate_m]
    return members if len(members) >= min_points else None


def box_cluster(scene: RadarScene, box_xyxy: Sequence[float], config: FusionConfig) -> Cluster | None:
    """The cluster of above-water returns inside one box (original image pixels), or None."""
    x1, y1, x2, y2 = box_xyxy
    u, v = scene.uv[:, 0], scene.uv[:, 1]
    with np.errstate(invalid="ignore"):
        inside = scene.above_water & (u >= x1) & (u < x2) & (v >= y1) & (v < y2)
    candidates = np.flatnonzero(inside)
    ranges = np.hypot(scene.body[candidates, 0], scene.body[candidates, 1])
    found = densest_cluster(ranges, config.range_gate_m, config.min_cluster_points)
    if found is None:
        return None
    members = candidates[found]
    x, y = np.median(scene.body[members, :2], axis=0)
    return Cluster(members, (float(x), float(y)))


def _median_or_none(values: np.ndarray) -> float | None:
    values = values[np.isfinite(values)]
    return float(np.median(values)) if values.size else None


def water_plane_position(geometry: CameraGeometry, box_xyxy: Sequence[float],
                         config: FusionConfig) -> tuple[float, float] | None:
    """Body (x, y) of the box's waterline centre, or None above the horizon or beyond the cap.
    A box cut off by the image's bottom edge gives the bottom row's distance: an upper bound."""
    x1, _, x2, y2 = box_xyxy
    v = min(float(y2), float(geometry.image_size[1]))
    x, y = geometry.pixels_to_water(np.array([(x1 + x2) / 2.0]), np.array([v]))
    x, y = float(x[0]), float(y[0])
    if not (math.isfinite(x) and x > 0 and math.hypot(x, y) <= config.max_water_plane_m):
        return None
    return x, y


def _polar(x: float, y: float) -> tuple[float, float]:
    return math.hypot(x, y), math.degrees(math.atan2(y, x))


def fuse(boxes_xyxy: np.ndarray, scores: np.ndarray, classes: np.ndarray, class_names: Sequence[str],
         scene: RadarScene | None, geometry: CameraGeometry, config: FusionConfig) -> list[Detection]:
    """One ``Detection`` per box (original image pixels); ``scene`` None = radar lost."""
    detections = []
    for box, score, class_id in zip(np.asarray(boxes_xyxy, np.float64).reshape(-1, 4), scores, classes):
        box_t = tuple(float(b) for b in box)
        detection = Detection(int(class_id), class_names[int(class_id)], float(score), box_t)
        cluster = box_cluster(scene, box_t, config) if scene is not None and len(scene) else None
        if cluster is not None:
            detection.position_body_m = cluster.position
            detection.range_m, detection.bearing_deg = _polar(*cluster.position)
            detection.radial_velocity_mps = _median_or_none(scene.doppler[cluster.members])
            detection.elevation_deg = _median_or_none(scene.elevation[cluster.members])
            detection.range_source, detection.radar_points = "radar", int(len(cluster.members))
        elif (position := water_plane_position(geometry, box_t, config)) is not None:
            detection.position_body_m = position
            detection.range_m, detection.bearing_deg = _polar(*position)
            detection.range_source = "water_plane"
        detections.append(detection)
    return detections

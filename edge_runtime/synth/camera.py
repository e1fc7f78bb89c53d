"""The synthetic vessel's camera and radar mounting, and the frames that tie them together.

Frames (all X right, Y down, Z forward, metres):
- world: fixed; the water surface is the plane Y = 0 (heights above the water are -Y);
- level: the camera's position in the world, not pitched (the vessel never rolls or yaws here);
- camera: level pitched down by ``pitch_deg``;
- radar: level shifted by ``radar_offset_m`` (the radar is mounted level, near the camera).

Pixel (i, j) covers [i, i+1) x [j, j+1); the principal point is the image centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge_runtime.waterscenes.schema import Calibration


@dataclass(frozen=True)
class CameraRig:
    width: int = 1920
    height: int = 1080
    hfov_deg: float = 64.0
    height_m: float = 1.4  # camera above the water
    pitch_deg: float = 2.0  # positive looks down
    radar_offset_m: tuple[float, float, float] = (0.05, 0.18, 0.10)  # radar origin in the level frame

    def __post_init__(self) -> None:
        if self.width < 16 or self.height < 16:
            raise ValueError(f"camera size {self.width}x{self.height} is too small: use at least 16x16")
        if not 10.0 <= self.hfov_deg <= 150.0:
            raise ValueError(f"hfov_deg {self.hfov_deg} is outside 10..150 degrees")
        if not 0.3 <= self.height_m <= 30.0:
            raise ValueError(f"camera height_m {self.height_m} is outside 0.3..30 m above the water")
        if not -10.0 <= self.pitch_deg <= 20.0:
            raise ValueError(f"pitch_deg {self.pitch_deg} is outside -10..20 degrees")
        if self.radar_offset_m[1] >= self.height_m:
            raise ValueError("the radar offset puts the radar under the water: reduce radar_offset_m[1]")

    @property
    def focal_px(self) -> float:
        return self.width / 2.0 / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def K(self) -> np.ndarray:
        f = self.focal_px
        return np.array([[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]])

    @property
    def R_camera_level(self) -> np.ndarray:
        """Rotation taking level-frame vectors into the (pitched) camera frame."""
        p = math.radians(self.pitch_deg)
        c, s = math.cos(p), math.sin(p)
        return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])

    @property
    def radar_height_m(self) -> float:
        return self.height_m - self.radar_offset_m[1]

    def calibration(self) -> Calibration:
        """``Calibration(T_camera_radar, P)`` in the dataset's convention: uvw = P @ T @ xyz1."""
        T = np.eye(4)
        T[:3, :3] = self.R_camera_level
        T[:3, 3] = self.R_camera_level @ np.asarray(self.radar_offset_m, np.float64)
        P = np.hstack([self.K, np.zeros((3, 1))])
        return Calibration(T, P)

    def radar_position(self, ego_xz: tuple[float, float]) -> np.ndarray:
        """World position of the radar origin when the camera is above ``ego_xz``."""
        ox, oy, oz = self.radar_offset_m
        return np.array([ego_xz[0] + ox, -self.height_m + oy, ego_xz[1] + oz])

    def camera_position(self, ego_xz: tuple[float, float]) -> np.ndarray:
        return np.array([ego_xz[0], -self.height_m, ego_xz[1]])

    def pixel_rays_level(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Level-frame ray directions (..., 3) through continuous pixel coordinates u, v."""
        f = self.focal_px
        x, y = (u - self.width / 2.0) / f, (v - self.height / 2.0) / f
        cam = np.stack(np.broadcast_arrays(x, y, np.ones_like(x)), -1)
        return cam @ self.R_camera_level  # R^T applied to row vectors

    def water_hits(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Level-frame (X, Z) where the rays through (u, v) meet the water; NaN above the horizon."""
        ray = self.pixel_rays_level(u, v)
        down = ray[..., 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(down > 1e-9, self.height_m / down, np.nan)
        return ray[..., 0] * t, ray[..., 2] * t

    @property
    def horizon_row(self) -> float:
        """Image row (continuous) of the horizon."""
        return self.height / 2.0 - self.focal_px * math.tan(math.radians(self.pitch_deg))

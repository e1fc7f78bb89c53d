"""The synthetic vessel's camera and radar mounting, and the frames that tie them together.

Frames (all X right, Y down, Z forward, metres):
- world: fixed; the water surface is the plane Y = 0 (heights above the water are -Y);
- level: the camera's position in the world, not pitched (the vessel never rolls or yaws here);
- camera: level pitched down by ``pitch_deg``;
- radar: level shifted by ``radar_offset_m`` (the radar is mounted level, near the camera).

Pixel (i, j) covers [i, i+1) x [j, j+1); the principal point is the image centre.

The intrinsics, the pitch and the radar extrinsics are the runtime's own
(``perception.geometry.CameraGeometry.from_mounting``), so the calibration the synthetic world
writes is, by construction, the one perception would derive from the same mounting.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from edge_runtime.perception.geometry import CameraGeometry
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

    @cached_property
    def geometry(self) -> CameraGeometry:
        """This mounting as the runtime's camera geometry (intrinsics, pitch, radar extrinsics)."""
        return CameraGeometry.from_mounting((self.width, self.height), self.hfov_deg, self.height_m, self.pitch_deg,
                                            self.radar_offset_m)

    @property
    def focal_px(self) -> float:
        return self.geometry.focal_px

    @property
    def K(self) -> np.ndarray:
        return self.geometry.K

    @property
    def R_camera_level(self) -> np.ndarray:
        """Rotation taking level-frame vectors into the (pitched) camera frame."""
        return self.geometry.R_camera_level

    @property
    def radar_height_m(self) -> float:
        return self.height_m - self.radar_offset_m[1]

    def calibration(self) -> Calibration:
        """``Calibration(T_camera_radar, P)`` in the dataset's convention: uvw = P @ T @ xyz1."""
        return self.geometry.calibration

    def radar_position(self, ego_xz: tuple[float, float]) -> np.ndarray:
        """World position of the radar origin when the camera is above ``ego_xz``."""
        ox, oy, oz = self.radar_offset_m
        return np.array([ego_xz[0] + ox, -self.height_m + oy, ego_xz[1] + oz])

    def camera_position(self, ego_xz: tuple[float, float]) -> np.ndarray:
        return np.array([ego_xz[0], -self.height_m, ego_xz[1]])

    def water_hits(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Level-frame (X, Z) where the rays through (u, v) meet the water; NaN above the horizon."""
        forward, right = self.geometry.pixels_to_water(u, v)  # body x forward = level Z, y right = level X
        return right, forward

    @property
    def horizon_row(self) -> float:
        """Image row (continuous) of the horizon."""
        return self.height / 2.0 - self.focal_px * math.tan(math.radians(self.pitch_deg))

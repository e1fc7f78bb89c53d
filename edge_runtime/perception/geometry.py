"""Where things are: the camera's mounting over a flat water plane, and the body frame.

Frames (metres):
- radar: the sensor's own X right, Y down, Z forward (the WaterScenes convention);
- camera: the same axes, ``uvw = K @ p_camera``; ``p_camera = T_camera_radar @ p_radar``;
- level: the camera frame un-pitched (X right, Y down, Z forward, Y vertical), origin at the camera;
- body: x forward, y right, z down (FRD, as MAVLink's BODY_FRD), origin on the water surface right
  below the camera, so a point's height above the water is ``-z``.

The vessel is assumed level (no roll, no heave): pitch and height come from the mounting. A
pitching sea moves the horizon and so the water-plane ranges; radar ranges do not depend on it.
Pixel ``i`` covers ``[i, i + 1)`` (letterbox.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge_runtime.waterscenes.schema import Calibration

# Rays flatter than this (below the horizontal) meet the water too far away to mean anything.
MIN_RAY_DOWN = 1e-6


@dataclass(frozen=True, eq=False)
class CameraGeometry:
    """A pinhole camera ``height_m`` above the water, pitched down by ``pitch_deg``, and the radar
    placed relative to it by ``T_camera_radar``."""

    image_size: tuple[int, int]  # (width, height) of the camera image
    K: np.ndarray  # (3, 3) intrinsics
    T_camera_radar: np.ndarray  # (4, 4)
    height_m: float
    pitch_deg: float

    def __post_init__(self) -> None:
        w, h = self.image_size
        if not (w > 0 and h > 0):
            raise ValueError(f"image_size must be positive (width, height), got {self.image_size}")
        if not (math.isfinite(self.height_m) and self.height_m > 0):
            raise ValueError(f"camera height_m must be a positive number of metres above the water, got {self.height_m}")
        if not (math.isfinite(self.pitch_deg) and -45 < self.pitch_deg < 90):
            raise ValueError(f"camera pitch_deg must lie in (-45, 90) degrees (positive looks down), got {self.pitch_deg}")
        object.__setattr__(self, "K", np.asarray(self.K, np.float64).reshape(3, 3))
        object.__setattr__(self, "T_camera_radar", np.asarray(self.T_camera_radar, np.float64).reshape(4, 4))
        object.__setattr__(self, "image_size", (int(w), int(h)))

    @classmethod
    def from_calibration(cls, calib: Calibration, image_size: tuple[int, int], height_m: float,
                         pitch_deg: float) -> "CameraGeometry":
        """From a WaterScenes-style ``P`` (3x4) and ``T_camera_radar``; a translation in ``P``'s last
        column (``P = K [I | t]``) is folded into ``T``."""
        K = calib.P[:, :3]
        if abs(np.linalg.det(K)) < 1e-9:
            raise ValueError(f"calibration P has a singular left 3x3 block, not a camera matrix: {calib.P.tolist()}")
        shift = np.eye(4)
        shift[:3, 3] = np.linalg.solve(K, calib.P[:, 3])
        return cls(image_size, K, shift @ calib.T_camera_radar, height_m, pitch_deg)

    @classmethod
    def from_mounting(cls, image_size: tuple[int, int], hfov_deg: float, height_m: float, pitch_deg: float,
                      radar_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> "CameraGeometry":
        """An ideal camera (principal point at the image centre, square pixels) with a level radar
        at ``radar_offset_m`` (level frame: right, down, forward) from it; the synthetic world's
        camera (``synth.camera.CameraRig``) is this geometry too."""
        if not 1.0 <= hfov_deg <= 179.0:
            raise ValueError(f"camera hfov_deg must lie in 1..179 degrees, got {hfov_deg}")
        w, h = image_size
        f = w / 2.0 / math.tan(math.radians(hfov_deg) / 2.0)
        K = np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])
        R = _pitch_rotation(pitch_deg)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = R @ np.asarray(radar_offset_m, np.float64)
        return cls(image_size, K, T, height_m, pitch_deg)

    @property
    def calibration(self) -> Calibration:
        """The same camera as a ``Calibration`` (``P = K [I | 0]``), for radar_pixels and REVP."""
        return Calibration(self.T_camera_radar.copy(), np.hstack([self.K, np.zeros((3, 1))]))

    @property
    def R_camera_level(self) -> np.ndarray:
        return _pitch_rotation(self.pitch_deg)

    @property
    def focal_px(self) -> float:
        """Horizontal focal length in pixels."""
        return float(self.K[0, 0])

    def pixels_to_water(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Body (x, y) where the rays through pixels (u, v) meet the water; NaN at or above the horizon."""
        u, v = np.broadcast_arrays(np.asarray(u, np.float64), np.asarray(v, np.float64))
        pixels = np.stack([u, v, np.ones_like(u)], axis=-1)
        rays = np.linalg.solve(self.K, pixels.reshape(-1, 3).T).T @ self.R_camera_level  # level frame rows
        down = rays[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(down > MIN_RAY_DOWN, self.height_m / down, np.nan)
        return (rays[:, 2] * scale).reshape(u.shape), (rays[:, 0] * scale).reshape(u.shape)

    def body_to_pixels(self, x: np.ndarray, y: np.ndarray, z: np.ndarray | float = 0.0) -> np.ndarray:
        """Pixels (..., 2) of body points; NaN for points behind the camera."""
        x, y, z = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(z, np.float64))
        level = np.stack([y, z + self.height_m, x], axis=-1).reshape(-1, 3)
        uvw = level @ (self.K @ self.R_camera_level).T
        w = uvw[:, 2]
        uv = np.full((len(w), 2), np.nan)
        front = w > 1e-6
        uv[front] = uvw[front, :2] / w[front, None]
        return uv.reshape(x.shape + (2,))

    def radar_to_body(self, xyz: np.ndarray) -> np.ndarray:
        """Radar-frame points (N, 3) to body (N, 3): x forward, y right, z down (height = -z)."""
        xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
        camera = xyz @ self.T_camera_radar[:3, :3].T + self.T_camera_radar[:3, 3]
        level = camera @ self.R_camera_level  # R^T applied to row vectors
        return np.column_stack([level[:, 2], level[:, 0], level[:, 1] - self.height_m])


def _pitch_rotation(pitch_deg: float) -> np.ndarray:
    """Level-frame vectors into the camera frame pitched down by ``pitch_deg``."""
    p = math.radians(pitch_deg)
    c, s = math.cos(p), math.sin(p)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])

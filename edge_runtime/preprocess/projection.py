"""Radar points to image pixels: the one projection used by the synthetic world, training and the
runtime: ``[u v w] = P T [x y z 1]``, pixel ``(u/w, v/w)``, with ``T`` the 4x4 radar-to-camera
transform and ``P`` the 3x4 camera projection of the calib file (docs/reference.md, "Calibration")."""

from __future__ import annotations

import numpy as np

from edge_runtime.waterscenes.schema import Calibration, RadarPoints

# Points closer than this in front of the camera have no meaningful pixel.
MIN_DEPTH_M = 0.1


def project_to_image(calib: Calibration, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project radar-frame points (N, 3) through P @ T.

    Returns pixels (N, 2) float64 and the homogeneous depth w (N,); points with
    w <= MIN_DEPTH_M (behind or at the camera) get NaN pixels.
    """
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    m = calib.radar_to_image
    uvw = xyz @ m[:, :3].T + m[:, 3]
    w = uvw[:, 2]
    valid = w > MIN_DEPTH_M
    uv = np.full((len(xyz), 2), np.nan)
    uv[valid] = uvw[valid, :2] / w[valid, None]
    return uv, w


def radar_pixels(points: RadarPoints, calib: Calibration | None, prefer_csv_uv: bool = True) -> np.ndarray:
    """Pixel (u, v) of every radar point in the original image, NaN where it has none.

    The dataset's precomputed u, v are preferred (its calib files cannot always reproduce them);
    live radar, which has no u, v, goes through P @ T. Rows whose u or v is NaN fall back to the
    projection when a calibration is given.
    """
    uv = np.stack([points["u"], points["v"]], axis=1) if prefer_csv_uv else np.full((len(points), 2), np.nan)
    missing = ~np.isfinite(uv).all(axis=1)
    if calib is not None and missing.any():
        xyz = np.stack([points["x"], points["y"], points["z"]], axis=1)[missing]
        uv[missing] = project_to_image(calib, xyz)[0]
    return uv

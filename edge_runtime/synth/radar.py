"""The 4D radar: returns from the objects (on their surfaces, more for big and near ones), from the
shore, multipath ghosts mirrored in the water surface, sea clutter, false alarms and, in rain, a
little near-range clutter. Nothing else about the weather or light reaches it.

Conventions of the returned columns (RADAR_COLUMNS):
- x, y, z in the radar frame (X right, Y down, Z forward); range = |xyz|;
- azimuth = atan2(x, z) (positive to the right), elevation = atan2(-y, hypot(x, z)) (positive up), degrees;
- doppler = range rate (m/s, positive = moving away), relative to the moving radar;
- comp_velocity = the same radial speed with the ego motion removed (0 for anything fixed);
- comp_height = height above the water surface (m);
- u, v through ``edge_runtime.preprocess.projection``; label -1 / instance -1 for non-objects.

Every point has a pixel, as in the real dataset, whose precomputed u, v may fall outside the
image but are never empty: a point the camera cannot project (at or behind its image plane, e.g.
a near return that ego-motion compensation moves behind the vessel) is not written.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge_runtime.preprocess.projection import project_to_image
from edge_runtime.synth.camera import CameraRig
from edge_runtime.synth.scene import Scene
from edge_runtime.waterscenes.schema import Calibration, RadarPoints, radar_spherical


@dataclass(frozen=True)
class RadarSpec:
    max_range_m: float = 200.0
    azimuth_fov_deg: float = 120.0
    elevation_fov_deg: float = 30.0
    range_sigma_m: float = 0.08
    azimuth_sigma_deg: float = 0.3
    elevation_sigma_deg: float = 0.5
    doppler_sigma: float = 0.06
    power_sigma_db: float = 2.0
    noise_floor_db: float = 6.0
    object_density: float = 3.0  # returns per sqrt(m^2 of RCS) at 40 m
    max_object_returns: int = 90
    multipath_fraction: float = 0.25
    sea_clutter: float = 150.0  # mean count at sea state 1
    shore_returns: float = 110.0
    false_alarms: float = 14.0
    rain_clutter: float = 70.0  # mean count at rain level 1


@dataclass
class _Returns:
    """True (noise-free) returns in the world, before the radar's measurement errors."""

    world: np.ndarray  # (N, 3)
    velocity: np.ndarray  # (N, 3) world velocity of the reflector
    power: np.ndarray  # (N,) dB before noise
    label: np.ndarray
    instance: np.ndarray

    @staticmethod
    def join(parts: list["_Returns"]) -> "_Returns":
        fields = ("world", "velocity", "power", "label", "instance")
        return _Returns(*(np.concatenate([getattr(p, f) for p in parts]) for f in fields))


def _empty() -> _Returns:
    return _Returns(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0))


def _cartesian(r: np.ndarray, az_deg: np.ndarray, el_deg: np.ndarray) -> np.ndarray:
    az, el = np.radians(az_deg), np.radians(el_deg)
    return np.column_stack([r * np.cos(el) * np.sin(az), -r * np.sin(el), r * np.cos(el) * np.cos(az)])


def _object_returns(scene: Scene, t: float, origin: np.ndarray, spec: RadarSpec, rng: np.random.Generator) -> _Returns:
    """Scatterers inside each object's solids (so on the object), hidden behind nearer objects
    (by their angular extent) dropped."""
    items = []
    extents = []
    for obj in scene.objects:
        parts = obj.world_parts(t)
        verts = np.vstack(parts) - origin
        r, az, el = radar_spherical(verts)
        extents.append((float(np.linalg.norm(verts.mean(0))), az.min(), az.max(), el.min(), el.max()))
        centre_range = extents[-1][0]
        lam = spec.object_density * math.sqrt(obj.model.rcs_m2) * 40.0 / max(centre_range, 10.0)
        lam = min(lam, spec.max_object_returns)
        n = int(rng.poisson(lam))
        volumes = np.array([p.volume_proxy for p in obj.model.parts])
        which = rng.choice(len(parts), size=n, p=volumes / volumes.sum())
        world = np.zeros((n, 3))
        for k in np.unique(which):
            sel = which == k
            weights = rng.gamma(0.35, size=(int(sel.sum()), len(parts[k])))  # sparse weights: near the surface
            weights /= weights.sum(1, keepdims=True)
            world[sel] = weights @ parts[k]
        _, _, velocity, _ = obj.pose(t)
        vel = np.tile([velocity[0], 0.0, velocity[1]], (n, 1))
        dist = np.linalg.norm(world - origin, axis=1)
        power = 10 * np.log10(obj.model.rcs_m2 / max(lam, 1.0)) + 40 * np.log10(60.0 / np.maximum(dist, 1.0)) + 18.0
        items.append((obj, world, vel, power))
    out = []
    for i, (obj, world, vel, power) in enumerate(items):
        if len(world) == 0:
            continue
        r, az, el = radar_spherical(world - origin)
        hidden = np.zeros(len(world), bool)
        for j, (rj, a0, a1, e0, e1) in enumerate(extents):
            if j != i and rj < extents[i][0]:
                hidden |= (az > a0) & (az < a1) & (el > e0) & (el < e1) & (r > rj)
        keep = ~hidden
        n = int(keep.sum())
        out.append(_Returns(world[keep], vel[keep], power[keep], np.full(n, obj.class_index), np.full(n, obj.instance)))
    return _Returns.join(out) if out else _empty()


def _multipath(objects: _Returns, spec: RadarSpec, rng: np.random.Generator) -> _Returns:
    """Ghosts of object returns mirrored in the water surface (Y = 0): below the water, weaker."""
    pick = rng.random(len(objects.world)) < spec.multipath_fraction
    world = objects.world[pick].copy()
    world[:, 1] = -world[:, 1]
    n = len(world)
    power = objects.power[pick] - rng.uniform(4, 10, n)
    return _Returns(world, objects.velocity[pick], power, np.full(n, -1), np.full(n, -1))


def _sea_clutter(scene: Scene, origin: np.ndarray, spec: RadarSpec, rng: np.random.Generator) -> _Returns:
    n = int(rng.poisson(spec.sea_clutter * (0.3 + scene.sea_state)))
    r = 3.0 + rng.exponential(16.0, n)
    az = np.radians(rng.uniform(-spec.azimuth_fov_deg / 2, spec.azimuth_fov_deg / 2, n))
    height = rng.normal(0, 0.1 + 0.3 * scene.sea_state, n)  # wave crests
    world = np.column_stack([origin[0] + r * np.sin(az), height, origin[2] + r * np.cos(az)])
    on_water = scene.shore.contains(world[:, [0, 2]])
    world = world[on_water]
    n = len(world)
    velocity = np.column_stack([rng.normal(0, 0.3, n), np.zeros(n), rng.normal(0, 0.3, n)])
    return _Returns(world, velocity, spec.noise_floor_db + rng.exponential(5.0, n), np.full(n, -1), np.full(n, -1))


def _shore_returns(scene: Scene, origin: np.ndarray, spec: RadarSpec, rng: np.random.Generator) -> _Returns:
    points = scene.shore.points
    rel = points - origin[[0, 2]]
    dist = np.linalg.norm(rel, axis=1)
    bearing = np.degrees(np.arctan2(rel[:, 0], rel[:, 1]))
    near = np.flatnonzero((dist < spec.max_range_m) & (np.abs(bearing) < spec.azimuth_fov_deg / 2))
    if len(near) == 0:
        return _empty()
    n = int(rng.poisson(spec.shore_returns))
    pick = rng.choice(near, size=n)
    heights = scene.shore.heights[pick] * rng.random(n) ** 2
    world = np.column_stack([points[pick, 0], -heights, points[pick, 1]]) + rng.normal(0, 0.5, (n, 3)) * [1, 0, 1]
    d = np.maximum(dist[pick], 1.0)
    power = 15 + 40 * np.log10(60.0 / d) + rng.normal(0, 4, n)
    return _Returns(world, np.zeros((n, 3)), power, np.full(n, -1), np.full(n, -1))


def _false_alarms(origin: np.ndarray, spec: RadarSpec, rng: np.random.Generator, count: float,
                  max_range: float) -> _Returns:
    n = int(rng.poisson(count))
    r = rng.uniform(1.0, max_range, n)
    az = rng.uniform(-spec.azimuth_fov_deg / 2, spec.azimuth_fov_deg / 2, n)
    el = rng.uniform(-spec.elevation_fov_deg / 2, spec.elevation_fov_deg / 2, n)
    world = _cartesian(r, az, el) + origin
    velocity = rng.normal(0, 3.0, (n, 3)) * [1, 0, 1]
    return _Returns(world, velocity, spec.noise_floor_db + rng.exponential(3.0, n), np.full(n, -1), np.full(n, -1))


def measure(scene: Scene, t: float, timestamp: float, rig: CameraRig, calib: Calibration, spec: RadarSpec,
            rng: np.random.Generator, rain: float = 0.0, rain_rng: np.random.Generator | None = None) -> RadarPoints:
    """One radar frame at scene time ``t`` (stamped ``timestamp``). ``rain_rng`` draws the rain
    clutter only, so a scene gives the same returns in any weather apart from that clutter."""
    ego = scene.ego_xz(t)
    origin = rig.radar_position(ego)
    ego_velocity = np.array([0.0, 0.0, scene.ego_speed])
    objects = _object_returns(scene, t, origin, spec, rng)
    parts = [objects, _multipath(objects, spec, rng), _sea_clutter(scene, origin, spec, rng),
             _shore_returns(scene, origin, spec, rng),
             _false_alarms(origin, spec, rng, spec.false_alarms, spec.max_range_m)]
    if rain > 0:
        parts.append(_false_alarms(origin, spec, rain_rng or rng, spec.rain_clutter * rain, 25.0))
    returns = _Returns.join(parts)
    rel = returns.world - origin
    r, az, el = radar_spherical(rel)
    direction = rel / np.maximum(r, 1e-9)[:, None]
    radial_abs = (returns.velocity * direction).sum(1)
    radial_rel = ((returns.velocity - ego_velocity) * direction).sum(1)
    n = len(r)
    r = r + rng.normal(0, spec.range_sigma_m, n)
    az = az + rng.normal(0, spec.azimuth_sigma_deg, n)
    el = el + rng.normal(0, spec.elevation_sigma_deg, n)
    doppler_noise = rng.normal(0, spec.doppler_sigma, n)
    power = returns.power + rng.normal(0, spec.power_sigma_db, n)
    keep = ((r > 0.5) & (r < spec.max_range_m) & (np.abs(az) < spec.azimuth_fov_deg / 2)
            & (np.abs(el) < spec.elevation_fov_deg / 2) & (power > spec.noise_floor_db))
    xyz = _cartesian(r, az, el)
    uv, _ = project_to_image(calib, xyz)
    keep &= _has_pixel(uv)
    r, az, el, power, xyz, uv = r[keep], az[keep], el[keep], power[keep], xyz[keep], uv[keep]
    return RadarPoints.from_columns(
        timestamp=np.full(len(r), timestamp), range=r, doppler=radial_rel[keep] + doppler_noise[keep],
        azimuth=az, elevation=el, power=power, x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2],
        comp_height=rig.radar_height_m - xyz[:, 1], comp_velocity=radial_abs[keep] + doppler_noise[keep],
        u=uv[:, 0], v=uv[:, 1], label=returns.label[keep].astype(np.float64),
        instance=returns.instance[keep].astype(np.float64),
    )


def _has_pixel(uv: np.ndarray) -> np.ndarray:
    """Rows whose projection exists (``project_to_image`` gives NaN at or behind the camera)."""
    return np.isfinite(uv).all(axis=1)


def keep_in_boxes(points: RadarPoints, boxes: dict[int, np.ndarray], width: int, height: int) -> RadarPoints:
    """Object returns that fall in the image must fall in their object's box; the rest (blurred out
    by measurement noise, or of an object too small to label) are dropped. Returns outside the
    image are kept: the radar sees wider than the camera."""
    u, v, instance = points["u"], points["v"], points["instance"]
    in_image = np.isfinite(u) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    keep = (instance < 0) | ~in_image
    for inst, (x1, y1, x2, y2) in boxes.items():
        own = instance == inst
        keep |= own & (u >= x1) & (u <= x2) & (v >= y1) & (v <= y2)
    return points.select(keep)


def accumulate(frames: list[RadarPoints], frame_times: list[float], scene: Scene, rig: CameraRig,
               calib: Calibration) -> RadarPoints:
    """Stack radar frames into the radar frame of the first (the newest), compensating the ego's
    forward motion; range, angles and u, v are recomputed, everything else is kept, except points
    the shift leaves without a pixel."""
    t_now = frame_times[0]
    shifted = []
    for points, t in zip(frames, frame_times):
        data = points.data.copy()
        cols = points.columns
        dz = scene.ego_speed * (t - t_now)  # the radar was this far behind: points were that much farther
        xyz = np.stack([data[:, cols.index(c)] for c in ("x", "y", "z")], 1) + [0.0, 0.0, dz]
        r, az, el = radar_spherical(xyz)
        uv, _ = project_to_image(calib, xyz)
        for name, values in (("x", xyz[:, 0]), ("y", xyz[:, 1]), ("z", xyz[:, 2]), ("range", r), ("azimuth", az),
                             ("elevation", el), ("u", uv[:, 0]), ("v", uv[:, 1])):
            data[:, cols.index(name)] = values
        shifted.append(RadarPoints(data[_has_pixel(uv)], cols))
    return RadarPoints.concat(shifted)

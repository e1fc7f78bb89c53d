"""The REVP radar map: radar returns drawn into the letterboxed image's pixels as 4 channels
(range, elevation, velocity = doppler, power), so the radar branch sees the same geometry as the
image branch. One implementation, used by training and by the runtime.

Encoding. Every channel of a pixel with no return is exactly 0. A pixel with a return holds, per
channel, ``floor + (1 - floor) * clip((x - low) / (high - low), 0, 1)``: a linear map of the
physical value onto ``[floor, 1]``. So a real return is never 0, whatever its value: a stationary
buoy (doppler 0) on the horizon (elevation 0) is as visible as a fast boat. Signed quantities
(elevation, doppler) are centred (0 maps to the middle of the range), and the weakest power still
lands at ``floor``. The default ``floor`` of 0.05 is about 13 steps of an 8-bit quantised input
(1/255), so an INT8 model still tells a weak return from no return. Values past ``high`` or below
``low`` saturate at 1 or ``floor``: they stay present, only their magnitude is capped.

Geometry. Each point's pixel comes from ``radar_pixels`` (the CSV's u, v, else P @ T with a
calibration) in the original image, is mapped with the letterbox transform, and lands in pixel
``floor(u'), floor(v')`` (pixel i covers [i, i + 1), letterbox.py). Points outside the original
image are ignored (never drawn into the padding); splats are clipped to the image content, so the
padding stays 0 like the image's padding is "no data".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Sequence

import numpy as np

from edge_runtime.preprocess.letterbox import LetterboxTransform
from edge_runtime.preprocess.projection import radar_pixels
from edge_runtime.waterscenes.schema import Calibration, RadarPoints

REVP_CHANNELS: tuple[str, ...] = ("range", "elevation", "velocity", "power")
# Radar CSV column behind each REVP channel, in REVP_CHANNELS order.
REVP_SOURCE_COLUMNS: tuple[str, ...] = ("range", "elevation", "doppler", "power")
COLLISION_RULES: tuple[str, ...] = ("nearest", "strongest")
AGE_COLUMN = "age_s"


@dataclass(frozen=True)
class RevpConfig:
    """How radar returns become map values; stored in the model's metadata via ``to_dict``.

    ``collision`` decides which return a pixel shows when several land on it:
    - ``"nearest"`` (default): the smallest range wins. The closest obstacle along a line of
      sight is the one the boat hits first, so it must never be hidden by a stronger echo behind
      it (a wall behind a kayak).
    - ``"strongest"``: the highest power wins (what a clutter-averse map would keep).
    Ties are broken by the other values in a fixed order (range ascending / power descending,
    then elevation, then doppler ascending), so the map never depends on the order of the
    points; points equal in all four values write identical pixels.

    ``splat_radius`` r > 0 draws each return as a (2r + 1) x (2r + 1) square, centred on its
    pixel, with the same collision rule between overlapping squares.
    """

    range_max_m: float = 150.0  # the synthetic world and the runtime report objects out to 150 m
    elevation_limit_deg: float = 30.0
    velocity_limit_mps: float = 20.0
    power_min_db: float = 0.0
    power_max_db: float = 60.0
    floor: float = 0.05
    splat_radius: int = 0
    collision: str = "nearest"

    def __post_init__(self) -> None:
        positive = ("range_max_m", "elevation_limit_deg", "velocity_limit_mps")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"RevpConfig.{name} must be a positive finite number, got {value!r}")
        if not (math.isfinite(self.power_min_db) and math.isfinite(self.power_max_db)
                and self.power_max_db > self.power_min_db):
            raise ValueError(
                f"RevpConfig needs finite power_min_db < power_max_db, got "
                f"{self.power_min_db!r} and {self.power_max_db!r}"
            )
        if not 0 < self.floor < 1:
            raise ValueError(f"RevpConfig.floor must lie in (0, 1) so returns stay non-zero, got {self.floor!r}")
        if not (isinstance(self.splat_radius, (int, np.integer)) and 0 <= self.splat_radius <= 16):
            raise ValueError(f"RevpConfig.splat_radius must be an integer 0..16, got {self.splat_radius!r}")
        if self.collision not in COLLISION_RULES:
            raise ValueError(f"RevpConfig.collision must be one of {COLLISION_RULES}, got {self.collision!r}")

    def bounds(self) -> np.ndarray:
        """(4, 2) physical [low, high] per channel, in REVP_CHANNELS order."""
        e, v = self.elevation_limit_deg, self.velocity_limit_mps
        return np.array([[0.0, self.range_max_m], [-e, e], [-v, v], [self.power_min_db, self.power_max_db]])

    def normalise(self, features: np.ndarray) -> np.ndarray:
        """Physical values (N, 4) in REVP_CHANNELS order to map values (4, N) float32 in [floor, 1]."""
        low, high = self.bounds().T
        unit = np.clip((np.asarray(features, np.float64) - low) / (high - low), 0.0, 1.0)
        return (self.floor + (1.0 - self.floor) * unit).T.astype(np.float32)

    def to_dict(self) -> dict[str, float | int | str]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, values: dict[str, float | int | str]) -> "RevpConfig":
        """Strict: a missing or unknown key is an error, since a silently defaulted constant would
        feed the model differently scaled radar than it was trained on."""
        names = [f.name for f in fields(cls)]
        missing, unknown = [n for n in names if n not in values], [k for k in values if k not in names]
        if missing or unknown:
            raise ValueError(f"REVP config dict: missing keys {missing}, unknown keys {unknown}; expected {names}")
        converted: dict[str, float | int | str] = {}
        for f in fields(cls):
            value, kind = values[f.name], type(f.default)
            try:
                converted[f.name] = kind(value)
            except (TypeError, ValueError):
                raise ValueError(f"REVP config dict: {f.name}={value!r} is not a {kind.__name__}") from None
            if kind is int and converted[f.name] != value:
                raise ValueError(f"REVP config dict: {f.name}={value!r} is not a whole number")
        return cls(**converted)


@dataclass(frozen=True)
class RevpCounts:
    """What happened to a frame's points, for the runtime's health report."""

    total: int
    nonfinite: int  # dropped: a NaN/inf feature, or no usable u, v (and no x, y, z to project)
    outside: int  # a pixel outside the original image, or behind the camera
    placed: int  # drawn into the map (collisions included: several may share a pixel)


def _priority_order(features: np.ndarray, collision: str) -> np.ndarray:
    """Point indices, best first, under the collision rule (total order on the four values)."""
    rng, elevation, doppler, power = features.T
    keys = (doppler, elevation, -power, rng) if collision == "nearest" else (doppler, elevation, rng, -power)
    order = np.argsort(keys[-1], kind="stable")
    if np.any(np.diff(keys[-1][order]) == 0):  # ties: the full (slower) sort decides them
        order = np.lexsort(keys)  # np.lexsort: the last key is the primary one
    return order


def _usable_geometry(points: RadarPoints, calib: Calibration | None) -> np.ndarray:
    """Whether a point carries what it takes to find its pixel (u, v, or x, y, z with a calib)."""
    has = np.isfinite(points["u"]) & np.isfinite(points["v"])
    if calib is not None:
        has |= np.isfinite(points["x"]) & np.isfinite(points["y"]) & np.isfinite(points["z"])
    return has


def revp_map_with_counts(
    points: RadarPoints, transform: LetterboxTransform, config: RevpConfig, calib: Calibration | None = None
) -> tuple[np.ndarray, RevpCounts]:
    """The (4, H, W) float32 REVP map in the letterboxed image's pixels, and what became of the points."""
    dst_w, dst_h = transform.dst_size
    out = np.zeros((len(REVP_CHANNELS), dst_h, dst_w), np.float32)
    features = np.stack([points[c] for c in REVP_SOURCE_COLUMNS], axis=1)
    uv = radar_pixels(points, calib)
    finite = np.isfinite(features).all(axis=1) & _usable_geometry(points, calib)
    src_w, src_h = transform.src_size
    with np.errstate(invalid="ignore"):
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < src_w) & (uv[:, 1] >= 0) & (uv[:, 1] < src_h)
    keep = finite & inside
    counts = RevpCounts(len(points), int((~finite).sum()), int((finite & ~inside).sum()), int(keep.sum()))
    n = counts.placed
    if n == 0:
        return out, counts

    features, uv = features[keep], uv[keep]
    (res_w, res_h), x0, y0 = transform.resized_size, transform.pad_x, transform.pad_y
    dst = transform.points_to(uv)
    # clamp: float rounding may put u just below src_w onto the first padding column
    px = np.clip(np.floor(dst[:, 0]).astype(np.int64), x0, x0 + res_w - 1)
    py = np.clip(np.floor(dst[:, 1]).astype(np.int64), y0, y0 + res_h - 1)
    order = _priority_order(features, config.collision)
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n)
    # (pixel, rank) packed into one int64 key: after one sort, each pixel's best point comes first
    keys = (py * dst_w + px) * n + rank
    r = config.splat_radius
    if r:
        dy, dx = (a.ravel() for a in np.mgrid[-r : r + 1, -r : r + 1])
        keys = keys[:, None] + (dy * dst_w + dx) * n
        near_edge = (px - r < x0) | (px + r >= x0 + res_w) | (py - r < y0) | (py + r >= y0 + res_h)
        if near_edge.any():  # squares reaching past the content: drop their outer pixels
            on_image = np.ones(keys.shape, bool)
            ex, ey = px[near_edge, None] + dx, py[near_edge, None] + dy
            on_image[near_edge] = (ex >= x0) & (ex < x0 + res_w) & (ey >= y0) & (ey < y0 + res_h)
            keys = keys[on_image]
    key = np.sort(keys, axis=None)
    pixel = key // n
    first = np.ones(len(key), bool)
    first[1:] = pixel[1:] != pixel[:-1]
    winners = order[key[first] % n]
    out.reshape(len(REVP_CHANNELS), -1)[:, pixel[first]] = config.normalise(features)[:, winners]
    return out, counts


def revp_map(
    points: RadarPoints, transform: LetterboxTransform, config: RevpConfig, calib: Calibration | None = None
) -> np.ndarray:
    """The (4, H, W) float32 REVP map; use ``revp_map_with_counts`` to also learn what was dropped."""
    return revp_map_with_counts(points, transform, config, calib)[0]


def _frame_time(frame: RadarPoints) -> float:
    stamps = frame["timestamp"]
    stamps = stamps[np.isfinite(stamps)]
    return float(stamps.max()) if stamps.size else math.nan


def accumulate(frames: Sequence[RadarPoints], max_age_s: float | None = None) -> RadarPoints:
    """Several radar frames (oldest first, newest last) as one cloud with an ``age_s`` column.

    Ego motion is NOT compensated: every point keeps the x, y, z and u, v measured in its own
    frame. Over the short windows used (3 or 5 frames, a fraction of a second) a straight-running
    boat moves its old returns by little, but turning does not: a yaw rate w smears an old point
    sideways by about f * w * age pixels (f the focal length in pixels). The model is trained on
    clouds accumulated the same way, so it sees the same smear; keep windows short when turning.
    ``age_s`` (newest frame's time minus the point's timestamp, or its frame's time where the
    point has none) lets a caller weigh or drop old points. With ``max_age_s``, points older than
    that are dropped, and so are points of an older frame whose age is unknown (no timestamps);
    the newest frame is the current measurement and is always kept whole.
    """
    if max_age_s is not None and not max_age_s >= 0:
        raise ValueError(f"max_age_s must be a non-negative number of seconds or None, got {max_age_s!r}")
    if not frames:
        return RadarPoints.empty((AGE_COLUMN,))
    times = [_frame_time(f) for f in frames]
    known = [(i, t) for i, t in enumerate(times) if math.isfinite(t)]
    for (i, earlier), (j, later) in zip(known, known[1:]):
        if later < earlier:
            raise ValueError(
                f"radar frame {j} (t={later:.6f}) is older than frame {i} (t={earlier:.6f}); "
                f"pass frames oldest first, newest last"
            )
    newest = known[-1][1] if known else math.nan
    ages, keeps = [], []
    for i, (frame, frame_time) in enumerate(zip(frames, times)):
        stamps = frame["timestamp"]
        age = newest - np.where(np.isfinite(stamps), stamps, frame_time)
        is_newest = i == len(frames) - 1
        if is_newest:
            age = np.where(np.isfinite(age), age, 0.0)  # the current measurement is "now"
        ages.append(age)
        keeps.append(np.ones(len(frame), bool) if max_age_s is None or is_newest else age <= max_age_s)
    cloud = RadarPoints.concat([f.select(k) for f, k in zip(frames, keeps)])
    age = np.concatenate([a[k] for a, k in zip(ages, keeps)])
    if AGE_COLUMN in cloud.columns:
        data = cloud.data.copy()
        data[:, cloud.columns.index(AGE_COLUMN)] = age
        return RadarPoints(data, cloud.columns)
    return RadarPoints(np.column_stack([cloud.data, age]), cloud.columns + (AGE_COLUMN,))

"""What is out there: the waterway (shoreline, land heights), the objects and their motion, the
waves, the sun and the ego vessel. Everything is a smooth function of time, so one scene gives
both an independent frame (t = 0) and a time-consistent sequence."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np

from edge_runtime.synth.camera import CameraRig
from edge_runtime.synth.conditions import Conditions
from edge_runtime.synth.shapes import ObjectModel, build_model
from edge_runtime.waterscenes.schema import DETECTION_CLASSES

MIN_RANGE_M, MAX_RANGE_M = 5.0, 150.0
BEHIND_M = 3000.0  # how far behind the start the water polygon closes
SHORE_STEP_M = 4.0
WATER_GRID_M = 2.0

# Range (m) and speed (m/s) of each class; weights of the moving/floating classes.
CLASS_RANGE = {"buoy": (5, 120), "sailor": (5, 80), "ship": (30, 150), "boat": (6, 150), "vessel": (10, 150),
               "kayak": (5, 90), "pier": (5, 150)}
CLASS_SPEED = {"buoy": (0, 0), "sailor": (0, 1.2), "ship": (1.5, 7), "boat": (1, 10), "vessel": (1, 6),
               "kayak": (0.5, 2.2), "pier": (0, 0)}
FLOATING_WEIGHTS = {"buoy": 0.2, "sailor": 0.12, "ship": 0.18, "boat": 0.2, "vessel": 0.18, "kayak": 0.12}


@dataclass(frozen=True)
class Building:
    first: int  # shore sample indices covered
    last: int
    height: float
    color: tuple[float, float, float]
    window_color: tuple[int, int, int]


@dataclass
class Shore:
    """The waterline as a polyline in world (X, Z), ordered left to right, and the land above it."""

    points: np.ndarray  # (n, 2)
    heights: np.ndarray  # (n,) top of the land (trees, walls, buildings) above the water, m
    colors: np.ndarray  # (n, 3) BGR of the land at each sample
    wall_height: float  # quay wall (canals, moats); 0 = natural bank
    wall_color: tuple[float, float, float]
    buildings: list[Building]

    @property
    def water_polygon(self) -> np.ndarray:
        first, last = self.points[0], self.points[-1]
        return np.vstack([self.points, [last[0], -BEHIND_M], [first[0], -BEHIND_M]])

    @cached_property
    def _water_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """(origin xz, distance to the shore in m on a WATER_GRID_M grid, 0 on land): turns the
        many "is this on water?" questions of placement and sea clutter into lookups."""
        origin = self.points.min(0) - 20.0
        origin[1] = min(origin[1], -400.0)
        extent = self.points.max(0) + 20.0 - origin
        cols, rows = (np.ceil(extent / WATER_GRID_M).astype(int) + 1).tolist()
        mask = np.zeros((rows, cols), np.uint8)
        corners = np.round((self.water_polygon - origin) / WATER_GRID_M - 0.5).astype(np.int32)
        cv2.fillPoly(mask, [corners], 1)
        return origin, cv2.distanceTransform(mask, cv2.DIST_L2, 5) * WATER_GRID_M

    def contains(self, xz: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Which world points (N, 2) lie on water, more than ``margin`` m from the shore (to within
        the grid's resolution)."""
        origin, distance = self._water_grid
        cell = np.floor((np.asarray(xz, np.float64).reshape(-1, 2) - origin) / WATER_GRID_M).astype(np.int64)
        rows, cols = distance.shape
        inside = (cell[:, 0] >= 0) & (cell[:, 0] < cols) & (cell[:, 1] >= 0) & (cell[:, 1] < rows)
        out = np.zeros(len(cell), bool)
        out[inside] = distance[cell[inside, 1], cell[inside, 0]] > max(margin, 0.0)
        return out

    def inward_normals(self) -> np.ndarray:
        """Unit normals (n, 2) at each sample, pointing into the water."""
        tangent = np.gradient(self.points, axis=0)
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
        # walking left to right with the water on the near side: the water is to the right of (dx, dz)
        return np.column_stack([tangent[:, 1], -tangent[:, 0]])


@dataclass
class SceneObject:
    instance: int
    class_index: int
    model: ObjectModel
    start_xz: np.ndarray
    velocity_xz: np.ndarray
    heading: float  # radians, 0 = +Z; the heading of a moving object follows its velocity
    weave: tuple[float, float, float] = (0.0, 0.0, 0.0)  # lateral amplitude m, angular rate, phase
    bob: tuple[float, float, float] = (0.0, 0.0, 0.0)  # vertical amplitude m, angular rate, phase

    def pose(self, t: float) -> tuple[np.ndarray, float, np.ndarray, float]:
        """(position xz, heading, velocity xz, vertical offset) at time t (s)."""
        speed = float(np.linalg.norm(self.velocity_xz))
        amp, rate, phase = self.weave
        position = self.start_xz + self.velocity_xz * t
        velocity = self.velocity_xz.copy()
        heading = self.heading
        if speed > 1e-6:
            direction = self.velocity_xz / speed
            side = np.array([direction[1], -direction[0]])
            position = position + side * amp * math.sin(rate * t + phase)
            velocity = velocity + side * amp * rate * math.cos(rate * t + phase)
            heading = math.atan2(velocity[0], velocity[1])
        b_amp, b_rate, b_phase = self.bob
        return position, heading, velocity, b_amp * math.sin(b_rate * t + b_phase)

    def transform(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(rotation, offset) taking object-frame row vectors p to the world: p @ rotation + offset."""
        position, heading, _, dy = self.pose(t)
        c, s = math.cos(heading), math.sin(heading)
        rotation = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
        return rotation, np.array([position[0], dy, position[1]])

    def world_parts(self, t: float) -> list[np.ndarray]:
        """World vertices of each part at time t."""
        rotation, offset = self.transform(t)
        return [part.vertices @ rotation + offset for part in self.model.parts]

    @property
    def class_name(self) -> str:
        return DETECTION_CLASSES[self.class_index]


@dataclass(frozen=True)
class Waves:
    wavenumbers: np.ndarray  # (k, 2) rad/m in world x, z
    amplitudes: np.ndarray  # (k,) m
    omegas: np.ndarray  # (k,) rad/s
    phases: np.ndarray  # (k,)

    @property
    def wavelengths(self) -> np.ndarray:
        return 2 * np.pi / np.linalg.norm(self.wavenumbers, axis=1)


@dataclass
class Scene:
    shore: Shore
    objects: list[SceneObject]
    ego_speed: float  # m/s along +Z
    waves: Waves
    sea_state: float  # 0 calm .. 1 choppy
    sun_direction: np.ndarray  # world unit vector towards the sun (or moon)
    water_color: tuple[float, float, float]
    droplets: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (n, 3) x, y, radius; fractions of width

    def ego_xz(self, t: float) -> tuple[float, float]:
        return 0.0, self.ego_speed * t


WATER_COLORS = {"river": (70, 95, 85), "lake": (105, 90, 55), "canal": (70, 100, 80), "moat": (55, 80, 62)}
TREE_COLORS = np.array([[40, 80, 45], [35, 95, 60], [50, 105, 75], [30, 70, 50], [60, 110, 95]], np.float64)
BUILDING_COLORS = [(170, 180, 190), (120, 130, 150), (80, 90, 150), (190, 200, 205), (140, 150, 160), (90, 110, 170)]


def _smooth_noise(rng: np.random.Generator, s: np.ndarray, scales: tuple[float, ...]) -> np.ndarray:
    """Sum of random sinusoids over arc length s: a cheap 1-D value noise in about -1..1."""
    out = np.zeros_like(s)
    for scale in scales:
        out += np.sin(2 * np.pi * s / (scale * rng.uniform(0.7, 1.3)) + rng.uniform(0, 2 * np.pi)) / len(scales)
    return out


def _resample(polyline: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    samples = np.linspace(0.0, s[-1], max(int(s[-1] / step), 2))
    return np.column_stack([np.interp(samples, s, polyline[:, 0]), np.interp(samples, s, polyline[:, 1])])


def _layout(waterway: str, rng: np.random.Generator) -> tuple[np.ndarray, float, float]:
    """The waterline polyline, the quay wall height, the share of shore that is built up."""
    if waterway == "lake":
        radius = rng.uniform(140.0, 650.0)
        angles = np.radians(np.linspace(-100, 100, 400))
        r = radius * (1 + 0.18 * _smooth_noise(rng, angles * radius, (radius * 0.8, radius * 0.3, 60.0)))
        return np.column_stack([r * np.sin(angles), r * np.cos(angles)]), 0.0, 0.2
    width, far, wall, built = {
        "river": (rng.uniform(50, 260), rng.uniform(150, 450), 0.0, 0.3),
        "canal": (rng.uniform(18, 55), rng.uniform(150, 500), rng.uniform(0.8, 2.0), 0.8),
        "moat": (rng.uniform(14, 40), rng.uniform(90, 260), rng.uniform(1.5, 4.0), 0.5),
    }[waterway]
    left = -width * rng.uniform(0.25, 0.75)
    right = left + width
    back = -BEHIND_M / 10
    corners = np.array([[left, back], [left, far], [right, far * rng.uniform(0.9, 1.1)], [right, back]])
    return corners, wall, built


def sample_shore(waterway: str, rng: np.random.Generator) -> Shore:
    line, wall, built = _layout(waterway, rng)
    points = _resample(line, SHORE_STEP_M)
    n = len(points)
    s = np.arange(n) * SHORE_STEP_M
    if wall == 0.0 and waterway != "lake":  # natural river banks wander
        tangent = np.gradient(points, axis=0)
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
        wander = 4.0 * _smooth_noise(rng, s, (180.0, 60.0, 25.0))
        points = points + np.column_stack([tangent[:, 1], -tangent[:, 0]]) * wander[:, None]
    trees = rng.uniform(8, 18) + 6 * _smooth_noise(rng, s, (90.0, 23.0, 9.0)) + rng.normal(0, 1.2, n)
    trees = np.clip(trees, 2.0, 35.0)
    base = TREE_COLORS[rng.integers(len(TREE_COLORS), size=n)]
    colors = base * (0.75 + 0.5 * (0.5 + 0.5 * _smooth_noise(rng, s, (40.0, 11.0))))[:, None]
    heights = trees.copy()
    buildings: list[Building] = []
    i = int(rng.integers(0, 8))
    while i < n - 2:
        span = int(rng.integers(2, 10))
        if rng.random() < built:
            height = rng.uniform(5.0, 32.0) if waterway != "moat" else rng.uniform(6.0, 14.0)
            last = min(i + span, n - 1)
            color = BUILDING_COLORS[int(rng.integers(len(BUILDING_COLORS)))]
            window = (80, 200, 250) if rng.random() < 0.7 else (230, 230, 200)
            buildings.append(Building(i, last, height, tuple(float(c) for c in color), window))
            heights[i:last + 1] = np.maximum(heights[i:last + 1], height)
        i += span + int(rng.integers(0, 6))
    heights = np.maximum(heights, wall)
    wall_color = (110.0, 125.0, 135.0) if waterway == "canal" else (95.0, 110.0, 120.0)
    return Shore(points, heights, colors, wall, wall_color, buildings)


def _place_pier(shore: Shore, instance: int, rng: np.random.Generator, placed: list[SceneObject]) -> SceneObject | None:
    model = build_model("pier", rng)
    dist = np.linalg.norm(shore.points, axis=1)
    bearing = np.degrees(np.arctan2(shore.points[:, 0], shore.points[:, 1]))
    candidates = np.flatnonzero((dist > 12) & (dist < MAX_RANGE_M) & (np.abs(bearing) < 50))
    normals = shore.inward_normals()
    for _ in range(10):
        if len(candidates) == 0:
            return None
        i = int(rng.choice(candidates))
        centre = shore.points[i] + normals[i] * (model.length / 2 - 1.0)
        tip = shore.points[i] + normals[i] * (model.length - 1.0)
        if not shore.contains(tip[None], 1.0)[0] or np.linalg.norm(centre) < MIN_RANGE_M + model.length / 2:
            continue
        if any(np.linalg.norm(centre - o.start_xz) < (model.length + o.model.length) / 2 + 2 for o in placed):
            continue
        heading = math.atan2(normals[i][0], normals[i][1])
        return SceneObject(instance, DETECTION_CLASSES.index("pier"), model, centre, np.zeros(2), heading)
    return None


def _place_floating(
    class_name: str, shore: Shore, instance: int, rig: CameraRig, rng: np.random.Generator, placed: list[SceneObject]
) -> SceneObject | None:
    model = build_model(class_name, rng)
    lo, hi = CLASS_RANGE[class_name]
    half_view = rig.hfov_deg / 2
    tries = 25
    r = lo + (hi - lo) * rng.random(tries) ** 1.4
    in_view = rng.random(tries) < 0.85
    bearing = np.radians(np.where(in_view, rng.uniform(-0.95, 0.95, tries) * half_view, rng.uniform(-55, 55, tries)))
    candidates = np.column_stack([r * np.sin(bearing), r * np.cos(bearing)])
    on_water = shore.contains(candidates, model.length / 2 + 1.5)
    for xz in candidates[on_water]:
        if any(np.linalg.norm(xz - o.start_xz) < (model.length + o.model.length) / 2 + 2 for o in placed):
            continue
        speed = rng.uniform(*CLASS_SPEED[class_name])
        channel = shore.wall_height > 0 or rng.random() < 0.5
        if channel:  # up or down the channel
            heading = (0.0 if rng.random() < 0.5 else math.pi) + rng.normal(0, 0.25)
        else:
            heading = rng.uniform(-math.pi, math.pi)
        velocity = speed * np.array([math.sin(heading), math.cos(heading)])
        weave = (rng.uniform(0, 0.6), rng.uniform(0.1, 0.4), rng.uniform(0, 2 * math.pi))
        if speed == 0:
            weave = (0.0, 0.0, 0.0)
        bob_amp = 0.03 if class_name in ("ship", "vessel") else 0.08
        bob = (bob_amp, rng.uniform(1.0, 2.5), rng.uniform(0, 2 * math.pi))
        return SceneObject(instance, DETECTION_CLASSES.index(class_name), model, xz, velocity, heading, weave, bob)
    return None


def sample_waves(rng: np.random.Generator, sea_state: float) -> Waves:
    base = rng.uniform(-math.pi, math.pi)
    wavelengths = np.array([0.9, 2.3, 5.5, 13.0]) * rng.uniform(0.8, 1.25, 4)
    directions = base + rng.normal(0, 0.45, 4)
    k = 2 * np.pi / wavelengths
    wavenumbers = np.column_stack([np.sin(directions), np.cos(directions)]) * k[:, None]
    amplitudes = wavelengths * rng.uniform(0.006, 0.016, 4) * (0.25 + sea_state)
    return Waves(wavenumbers, amplitudes, np.sqrt(9.81 * k), rng.uniform(0, 2 * np.pi, 4))


def sample_scene(
    rng: np.random.Generator, conditions: Conditions, rig: CameraRig, max_objects: int = 10, duration_s: float = 1.0
) -> Scene:
    """A random scene: waterway, 0-4 piers and up to ``max_objects`` floating objects of all classes.
    The ego speed is capped so that in ``duration_s`` the vessel stays 60 m off the shore ahead."""
    shore = sample_shore(conditions.waterway, rng)
    objects: list[SceneObject] = []
    n_piers = min(int(rng.poisson(1.3)), 4)
    for _ in range(n_piers):
        pier = _place_pier(shore, len(objects), rng, objects)
        if pier is not None:
            objects.append(pier)
    names = list(FLOATING_WEIGHTS)
    weights = np.array(list(FLOATING_WEIGHTS.values()))
    n_floating = min(2 + int(rng.poisson(3.5)), max_objects)
    for class_name in rng.choice(names, size=n_floating, p=weights / weights.sum()):
        obj = _place_floating(str(class_name), shore, len(objects), rig, rng, objects)
        if obj is not None:
            objects.append(obj)
    windy = {"sunny": 0.0, "overcast": 0.2, "rainy": 0.4, "snowy": 0.3}[conditions.weather]
    sea_state = float(np.clip(rng.uniform(0.0, 0.6) + windy, 0, 1))
    # all three drawn whatever the time, so that the draws that follow never depend on it
    elevations = {"daytime": rng.uniform(20, 60), "nightfall": rng.uniform(2, 8), "night": rng.uniform(20, 50)}
    sun_elevation = elevations[conditions.time]
    sun_azimuth = rng.uniform(-70, 70)
    el, az = math.radians(sun_elevation), math.radians(sun_azimuth)
    sun = np.array([math.cos(el) * math.sin(az), -math.sin(el), math.cos(el) * math.cos(az)])
    ahead = shore.points[(np.abs(shore.points[:, 0]) < 10) & (shore.points[:, 1] > 0), 1]
    room = float(ahead.min()) - 60.0 if len(ahead) else 1e9
    ego_speed = min(rng.uniform(0.0, 4.0), max(0.0, room) / max(duration_s, 1e-3))
    waves = sample_waves(rng, sea_state)
    # last: the lens, so that a scene with droplets is otherwise the same scene
    n_drops = int(rng.integers(6, 18)) if conditions.droplets else 0
    droplets = np.column_stack([rng.random(n_drops), rng.random(n_drops) * 0.6, rng.uniform(0.015, 0.06, n_drops)])
    return Scene(shore, objects, float(ego_speed), waves, sea_state, sun, WATER_COLORS[conditions.waterway], droplets)

"""Objects as a few convex solids each (hull, cabin, mast, person...), in the object's own frame:
X starboard, Y down (0 = waterline), Z towards the bow. Convex parts render exactly with
back-face culling and give the radar surfaces to scatter from."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

Color = tuple[int, int, int]  # BGR


@dataclass(frozen=True)
class Part:
    vertices: np.ndarray  # (n, 3) float64
    faces: tuple[tuple[int, ...], ...]  # vertex indices of each planar face
    color: Color

    @cached_property
    def face_centres(self) -> np.ndarray:
        return np.array([self.vertices[list(face)].mean(0) for face in self.faces])


    @cached_property
    def face_normals(self) -> np.ndarray:
        """Outward unit normals (faces are planar and convex: the first three vertices suffice;
        outward = away from the solid's centre)."""
        first = np.array([face[:3] for face in self.faces])
        a, b, c = self.vertices[first[:, 0]], self.vertices[first[:, 1]], self.vertices[first[:, 2]]
        n = np.cross(b - a, c - a)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        outward = ((self.face_centres - self.vertices.mean(0)) * n).sum(1) >= 0
        return np.where(outward[:, None], n, -n)

    @property
    def volume_proxy(self) -> float:
        """Bounding-box volume: how many radar scatterers this part gets, relatively."""
        extent = self.vertices.max(0) - self.vertices.min(0)
        return float(np.prod(np.maximum(extent, 0.05)))


def prism(outline_xz: np.ndarray, y_top: float, y_bottom: float, color: Color, top_scale: float = 1.0) -> Part:
    """A convex outline (k, 2) extruded from ``y_bottom`` up to ``y_top`` (y_top < y_bottom: up),
    its top outline scaled about the centroid by ``top_scale`` (tapered hulls, cones)."""
    outline = np.asarray(outline_xz, np.float64)
    k = len(outline)
    centre = outline.mean(0)
    top = centre + (outline - centre) * top_scale
    vertices = np.concatenate([
        np.column_stack([outline[:, 0], np.full(k, y_bottom), outline[:, 1]]),
        np.column_stack([top[:, 0], np.full(k, y_top), top[:, 1]]),
    ])
    sides = tuple((i, (i + 1) % k, k + (i + 1) % k, k + i) for i in range(k))
    faces = (tuple(range(k)), tuple(range(k, 2 * k))) + sides
    return Part(vertices, faces, color)


def box(centre: tuple[float, float, float], size: tuple[float, float, float], color: Color) -> Part:
    cx, cy, cz = centre
    sx, sy, sz = size
    outline = np.array([[-sx, -sz], [sx, -sz], [sx, sz], [-sx, sz]]) / 2 + [cx, cz]
    return prism(outline, cy - sy / 2, cy + sy / 2, color)


def polygon(k: int, radius: float) -> np.ndarray:
    angles = np.linspace(0, 2 * np.pi, k, endpoint=False)
    return np.column_stack([np.cos(angles), np.sin(angles)]) * radius


def hull(length: float, beam: float, freeboard: float, color: Color, bow: float = 0.3, stern: float = 0.0) -> Part:
    """A hull: pointed bow (``bow`` = fraction of the length), square stern or, with ``stern`` > 0,
    pointed (kayaks); the waterline outline is narrower than the deck (flare)."""
    half_l, half_b = length / 2, beam / 2
    bow_start = half_l - bow * length
    if stern > 0:
        stern_end = -half_l + stern * length
        deck = np.array([[0.0, -half_l], [half_b, stern_end], [half_b, bow_start], [0.0, half_l],
                         [-half_b, bow_start], [-half_b, stern_end]])
    else:
        deck = np.array([[-half_b, -half_l], [half_b, -half_l], [half_b, bow_start], [0.0, half_l],
                         [-half_b, bow_start]])
    part = prism(deck * [0.82, 0.94], -freeboard, 0.0, color)
    vertices = part.vertices.copy()
    k = len(deck)
    vertices[k:, 0], vertices[k:, 2] = deck[:, 0], deck[:, 1]
    return Part(vertices, part.faces, color)


def person(base_y: float, height: float, shirt: Color, z: float = 0.0, x: float = 0.0) -> list[Part]:
    """Legs, torso and head of a person standing (or sitting, with a small height) at ``base_y``."""
    legs = box((x, base_y - 0.24 * height, z), (0.32, 0.48 * height, 0.22), (60, 45, 40))
    torso = box((x, base_y - 0.64 * height, z), (0.42, 0.32 * height, 0.26), shirt)
    head = prism(polygon(8, 0.11) + [x, z], base_y - height, base_y - 0.8 * height, (120, 150, 190))
    return [legs, torso, head]


def _pick(rng: np.random.Generator, colors: list[Color]) -> Color:
    return colors[int(rng.integers(len(colors)))]


HULL_COLORS: list[Color] = [(235, 235, 235), (40, 40, 40), (40, 40, 150), (120, 60, 20), (30, 90, 30), (200, 200, 200)]
SHIRTS: list[Color] = [(20, 110, 240), (20, 200, 250), (40, 40, 200), (180, 90, 30), (50, 160, 60)]


@dataclass(frozen=True)
class ObjectModel:
    """An object's solids plus the sizes the world needs (placement, radar)."""

    parts: tuple[Part, ...]
    length: float
    beam: float
    height: float
    rcs_m2: float  # radar cross-section: drives the number of returns and their power
    lights: tuple[tuple[float, float, float], ...] = ()  # navigation lights (object frame)


def build_model(class_name: str, rng: np.random.Generator) -> ObjectModel:
    """A random object of a detection class, with plausible size, shape and colours."""
    return _BUILDERS[class_name](rng)


def _pier(rng: np.random.Generator) -> ObjectModel:
    length, width = rng.uniform(8, 35), rng.uniform(2.5, 6)
    deck_y = -rng.uniform(0.6, 1.6)
    wood = _pick(rng, [(60, 90, 120), (90, 110, 130), (150, 150, 145), (70, 80, 95)])
    parts = [box((0, deck_y, 0), (width, 0.35, length), wood)]
    for z in np.arange(-length / 2 + 0.5, length / 2, 4.0):
        for x in (-width / 2 + 0.2, width / 2 - 0.2):
            parts.append(box((x, deck_y / 2 + 0.1, z), (0.3, abs(deck_y) + 0.2, 0.3), (50, 60, 70)))
    if rng.random() < 0.5:  # railing posts along one side
        parts.append(box((width / 2 - 0.1, deck_y - 0.55, 0), (0.08, 0.9, length), (80, 80, 80)))
    return ObjectModel(tuple(parts), length, width, abs(deck_y) + 1.0, rcs_m2=rng.uniform(150, 800))


def _buoy(rng: np.random.Generator) -> ObjectModel:
    radius, height = rng.uniform(0.25, 0.7), rng.uniform(0.8, 2.2)
    color = _pick(rng, [(30, 30, 210), (40, 150, 30), (20, 200, 240), (20, 120, 250)])
    body = prism(polygon(10, radius), -height * 0.7, 0.0, color, top_scale=rng.uniform(0.3, 1.0))
    mark = prism(polygon(6, radius * 0.35), -height, -height * 0.7, (40, 40, 40))
    return ObjectModel((body, mark), 2 * radius, 2 * radius, height, rcs_m2=rng.uniform(1.0, 10.0),
                       lights=((0.0, -height, 0.0),))


def _sailor(rng: np.random.Generator) -> ObjectModel:
    height = rng.uniform(1.6, 1.88)
    board = prism(np.array([[-0.35, -1.4], [0.35, -1.4], [0.4, 1.0], [0.0, 1.6], [-0.4, 1.0]]), -0.12, 0.0,
                  _pick(rng, [(240, 240, 240), (30, 160, 240), (200, 120, 40)]))
    parts = [board, *person(-0.12, height, _pick(rng, SHIRTS))]
    paddle = box((0.35, -1.0, 0.2), (0.04, 1.9, 0.04), (30, 30, 30))
    return ObjectModel((*parts, paddle), 3.0, 0.8, height + 0.12, rcs_m2=rng.uniform(0.5, 1.5))


def _kayak(rng: np.random.Generator) -> ObjectModel:
    length = rng.uniform(3.0, 5.2)
    color = _pick(rng, [(20, 200, 250), (30, 30, 220), (200, 120, 30), (40, 180, 60)])
    body = hull(length, rng.uniform(0.55, 0.8), 0.28, color, bow=0.3, stern=0.3)
    paddler = person(-0.2, 0.85, _pick(rng, SHIRTS))
    paddle = box((0.0, -0.75, 0.0), (2.2, 0.04, 0.05), (40, 40, 40))
    return ObjectModel((body, *paddler, paddle), length, 0.7, 1.1, rcs_m2=rng.uniform(1.0, 3.0))


def _boat(rng: np.random.Generator) -> ObjectModel:
    length = rng.uniform(4.0, 9.0)
    beam, freeboard = length * rng.uniform(0.3, 0.38), rng.uniform(0.6, 1.2)
    parts = [hull(length, beam, freeboard, _pick(rng, HULL_COLORS), bow=0.32)]
    if rng.random() < 0.6:
        parts.append(box((0, -freeboard - 0.45, -length * 0.05), (beam * 0.7, 0.9, length * 0.3), (215, 215, 215)))
        parts.append(box((0, -freeboard - 0.75, length * 0.12), (beam * 0.65, 0.3, 0.06), (90, 70, 50)))  # windscreen
    else:
        parts.extend(person(-freeboard, 1.7, _pick(rng, SHIRTS), z=-length * 0.25))
    return ObjectModel(tuple(parts), length, beam, freeboard + 1.4, rcs_m2=rng.uniform(10, 80),
                       lights=((0.0, -freeboard - 1.2, length * 0.3),))


def _vessel(rng: np.random.Generator) -> ObjectModel:
    length = rng.uniform(10.0, 35.0)
    beam, freeboard = length * rng.uniform(0.22, 0.3), rng.uniform(1.5, 3.2)
    cabin_h = rng.uniform(2.2, 4.0)
    parts = [
        hull(length, beam, freeboard, _pick(rng, HULL_COLORS), bow=0.25),
        box((0, -freeboard - cabin_h / 2, -length * 0.1), (beam * 0.8, cabin_h, length * 0.35), (225, 225, 220)),
        box((0, -freeboard - cabin_h - 0.5, -length * 0.05), (beam * 0.6, 1.0, length * 0.18), (200, 200, 195)),
        box((0, -freeboard - cabin_h - 2.5, -length * 0.05), (0.2, 4.0, 0.2), (60, 60, 60)),  # mast
    ]
    top = freeboard + cabin_h + 4.5
    return ObjectModel(tuple(parts), length, beam, top, rcs_m2=rng.uniform(100, 900),
                       lights=((0.0, -top, -length * 0.05), (beam / 2, -freeboard - 0.5, length * 0.3),
                               (-beam / 2, -freeboard - 0.5, length * 0.3)))


def _ship(rng: np.random.Generator) -> ObjectModel:
    length = rng.uniform(40.0, 130.0)
    beam, freeboard = length * rng.uniform(0.13, 0.17), rng.uniform(3.0, 7.0)
    hull_color = _pick(rng, [(40, 40, 40), (40, 40, 140), (110, 60, 30), (60, 90, 60), (30, 30, 120)])
    bridge_h = rng.uniform(6.0, 12.0)
    parts = [
        hull(length, beam, freeboard, hull_color, bow=0.18),
        box((0, -freeboard - bridge_h / 2, -length * 0.36), (beam * 0.9, bridge_h, length * 0.12), (230, 230, 230)),
        box((0, -freeboard - bridge_h - 2.0, -length * 0.38), (2.0, 4.0, 2.0), (40, 40, 160)),  # funnel
    ]
    n_stacks = int(rng.integers(0, 6))
    for i in range(n_stacks):  # container stacks
        z = -length * 0.22 + i * length * 0.11
        color = _pick(rng, [(40, 40, 170), (160, 90, 30), (40, 140, 40), (30, 130, 200), (120, 120, 120)])
        parts.append(box((0, -freeboard - 1.3, z), (beam * 0.85, 2.6, length * 0.09), color))
    top = freeboard + bridge_h + 4.0
    return ObjectModel(tuple(parts), length, beam, top, rcs_m2=rng.uniform(2000, 20000),
                       lights=((0.0, -top, -length * 0.38), (beam / 2, -freeboard - 1.0, -length * 0.3),
                               (-beam / 2, -freeboard - 1.0, -length * 0.3), (0.0, -freeboard - 3, length * 0.45)))


_BUILDERS = {
    "pier": _pier, "buoy": _buoy, "sailor": _sailor, "ship": _ship,
    "boat": _boat, "vessel": _vessel, "kayak": _kayak,
}

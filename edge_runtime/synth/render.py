"""Draw a scene into a clean image and, from the very same polygons, an id map (sky, land, water,
one id per object); the masks and boxes come from the id map, so labels match the pixels exactly.

Everything is numpy/OpenCV fills: one polygon per visible face, the water shaded at a quarter
of the resolution (it is smooth) and scaled up. Haze and fog are folded into each thing's colour
as it is drawn (``Look.hazed``); exposure, rain, droplets and noise come afterwards (effects.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from edge_runtime.preprocess.projection import project_to_image
from edge_runtime.synth.camera import CameraRig
from edge_runtime.synth.scene import Scene, SceneObject
from edge_runtime.waterscenes.schema import (
    DETECTION_CLASSES, SEMANTIC_CLASSES, SEMANTIC_IGNORE, WATER_CLASS, Boxes, Calibration,
)

if TYPE_CHECKING:  # effects imports this module; the palette type is only needed for hints
    from edge_runtime.synth.effects import Look

ID_SKY, ID_LAND, ID_WATER = 0, 1, 2
FIRST_OBJECT_ID = 3
MAX_OBJECTS = 255 - FIRST_OBJECT_ID
# Labels follow the geometry, not the weather: an object with MIN_LABEL_PIXELS visible pixels is
# labelled even in thick fog or at night (the radar still sees it), flagged difficult when less than
# DIFFICULT_VISIBLE_SHARE of it shows past nearer objects or the fog lets less than
# DIFFICULT_TRANSMITTANCE of its contrast through. Fewer pixels: unlabelled, "ignore" in the semantic mask.
MIN_LABEL_PIXELS = 4
DIFFICULT_VISIBLE_SHARE = 0.5
DIFFICULT_TRANSMITTANCE = 0.25
NEAR_SHORE_M = 4.0  # shore closer than this (level Z) is not drawn: it is out of view anyway
WATER_SCALE = 4  # the water is shaded on a grid this many times coarser
SHORE_PATCH = 3  # shore samples per patch of one land colour
SHIFT = 4  # sub-pixel bits of OpenCV's fills
BIG = 1 << 24  # keeps far-off polygon vertices inside int32 after the shift


@dataclass
class ObjectView:
    """One object as the camera sees it."""

    instance: int
    class_index: int
    distance: float  # m from the camera
    full_pixels: int  # its silhouette, before nearer objects were drawn over it
    visible_pixels: int
    box: np.ndarray | None  # xyxy, pixel edges; None when unlabelled
    waterline_row: float
    difficult: bool  # mostly hidden by nearer objects, or by fog


@dataclass
class Light:
    u: float
    v: float
    radius: float
    color: tuple[int, int, int]


@dataclass
class Rendered:
    image: np.ndarray
    ids: np.ndarray  # uint8: ID_SKY, ID_LAND, ID_WATER, FIRST_OBJECT_ID + instance
    objects: list[ObjectView]
    lights: list[Light]

    def boxes(self) -> Boxes:
        labelled = [o for o in self.objects if o.box is not None]
        if not labelled:
            return Boxes.empty()
        return Boxes(np.stack([o.box for o in labelled]), np.array([o.class_index for o in labelled]),
                     np.array([o.difficult for o in labelled]))

    def instance_boxes(self) -> dict[int, np.ndarray]:
        return {o.instance: o.box for o in self.objects if o.box is not None}

    def semantic(self) -> np.ndarray:
        table = np.full(256, SEMANTIC_IGNORE, np.uint8)
        table[[ID_SKY, ID_LAND]] = SEMANTIC_CLASSES.index("background")
        table[ID_WATER] = SEMANTIC_CLASSES.index(WATER_CLASS)
        for o in self.objects:
            if o.box is not None:
                table[FIRST_OBJECT_ID + o.instance] = SEMANTIC_CLASSES.index(DETECTION_CLASSES[o.class_index])
        return cv2.LUT(self.ids, table)

    def free_space(self) -> np.ndarray:
        return (self.ids == ID_WATER).view(np.uint8)

    def waterline(self) -> np.ndarray:
        """A band (about 4 px at 1080 rows) where the water meets the shore or an object."""
        size = max(3, int(round(self.ids.shape[0] / 270)) | 1)
        kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (size, size))
        return cv2.morphologyEx(self.free_space(), cv2.MORPH_GRADIENT, kernel)


class _Projector:
    """World points to raster vertices for one pose, through the dataset projection."""

    def __init__(self, rig: CameraRig, calib: Calibration, ego_xz: tuple[float, float]) -> None:
        self.rig, self.calib = rig, calib
        self.radar_origin = rig.radar_position(ego_xz)
        self.camera = rig.camera_position(ego_xz)

    def uv(self, world: np.ndarray) -> np.ndarray:
        """Continuous pixels (N, 2); NaN behind the camera."""
        return project_to_image(self.calib, np.asarray(world, np.float64).reshape(-1, 3) - self.radar_origin)[0]

    @staticmethod
    def raster(uv: np.ndarray) -> np.ndarray:
        """Pixel (i, j) covers [i, i+1): OpenCV's integer vertices are pixel centres, hence -0.5."""
        return np.round(np.clip((uv - 0.5) * (1 << SHIFT), -BIG, BIG)).astype(np.int32)


def _fill(images: list[tuple[np.ndarray, object]], pts: np.ndarray) -> None:
    for target, value in images:
        cv2.fillPoly(target, [pts], value, lineType=cv2.LINE_8, shift=SHIFT)


def _sky(rig: CameraRig, look: Look) -> np.ndarray:
    rows = (np.arange(rig.height) + 0.5) / max(rig.horizon_row, 1.0)
    f = np.clip(rows, 0, 1)[:, None] ** 0.7
    column = np.asarray(look.sky_top) * (1 - f) + np.asarray(look.sky_horizon) * f
    column = column * (1 - look.sky_fog) + np.asarray(look.haze) * look.sky_fog
    return cv2.resize(column.astype(np.uint8)[:, None, :], (rig.width, rig.height), interpolation=cv2.INTER_NEAREST)


def _runs(mask: np.ndarray) -> list[np.ndarray]:
    """Index arrays of the contiguous True runs of a 1-D mask."""
    idx = np.flatnonzero(mask)
    if len(idx) == 0:
        return []
    return [r for r in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1) if len(r) >= 2]


def _draw_shore(image: np.ndarray, ids: np.ndarray, scene: Scene, proj: _Projector, look: Look,
                ego_xz: tuple[float, float], lights: list[Light]) -> tuple[np.ndarray, np.ndarray]:
    """Land band and water polygon; returns the bottom and top polylines (continuous uv) of the shore."""
    shore = scene.shore
    rig = proj.rig
    H, W = ids.shape
    n = len(shore.points)
    x, z = shore.points[:, 0], shore.points[:, 1]
    bottom, top = proj.uv(np.column_stack([x, np.zeros(n), z])), proj.uv(np.column_stack([x, -shore.heights, z]))
    valid = (z - ego_xz[1] > NEAR_SHORE_M) & np.isfinite(bottom).all(1) & np.isfinite(top).all(1)
    distance = np.linalg.norm(shore.points - np.asarray(ego_xz), axis=1)
    colors = look.hazed(shore.colors * look.ambient_land, distance)
    wall_colors = look.hazed(np.asarray(shore.wall_color) * look.ambient_land, distance)
    b_all, t_all = proj.raster(np.nan_to_num(bottom)), proj.raster(np.nan_to_num(top))
    w_all = proj.raster(np.nan_to_num(proj.uv(np.column_stack([x, np.full(n, -shore.wall_height), z]))))
    runs = _runs(valid)
    for run in runs:
        b, tp = b_all[run], t_all[run]
        _fill([(ids, ID_LAND), (image, tuple(float(c) for c in colors[run].mean(0)))], np.vstack([b, tp[::-1]]))
        # colour variation of the treeline, a few samples a patch; the patches share the band's
        # vertices, so they stay inside it
        for a in range(0, len(run) - 1, SHORE_PATCH):
            patch = run[a:a + SHORE_PATCH + 1]
            _fill([(image, tuple(float(c) for c in colors[patch[0]]))], np.vstack([b_all[patch], t_all[patch[::-1]]]))
            if shore.wall_height > 0:
                wall = np.vstack([b_all[patch], w_all[patch[::-1]]])
                _fill([(image, tuple(float(c) for c in wall_colors[patch[0]]))], wall)
        _draw_buildings(image, ids, scene, proj, look, run, distance, lights)
        # the water: everything under the waterline, out to the image edges
        first, last = b[0], b[-1]
        right, left, below = max(last[0], (W + 8) << SHIFT), min(first[0], -(8 << SHIFT)), (H + 8) << SHIFT
        close = np.array([[right, last[1]], [right, below], [left, below], [left, first[1]]], np.int32)
        _fill([(ids, ID_WATER)], np.vstack([b, close]))
    if not runs:  # no shore in view: open water up to the horizon
        v = int(np.clip(math.ceil(rig.horizon_row), 0, H))
        ids[v:] = ID_WATER
        line = np.array([[0.0, rig.horizon_row], [W, rig.horizon_row]])
        return line, line
    keep = np.concatenate(runs)
    return bottom[keep], top[keep]


def _draw_buildings(image: np.ndarray, ids: np.ndarray, scene: Scene, proj: _Projector, look: Look,
                    run: np.ndarray, distance: np.ndarray, lights: list[Light]) -> None:
    """One facade polygon per building and one dark window ribbon per floor (few fills, fast)."""
    shore = scene.shore
    normals = shore.inward_normals()
    f = proj.rig.focal_px
    for building in shore.buildings:
        first, last = max(building.first, int(run[0])), min(building.last, int(run[-1]))
        if last - first < 1:
            continue
        idx = np.arange(first, last + 1)
        pts = shore.points[idx]
        m = len(idx)
        floors = np.arange(1.8, building.height - 1.2, 3.2)
        # heights of the facade outline and of each window ribbon, projected in one go
        levels = np.concatenate([[0.0, building.height], np.column_stack([floors, floors + 1.3]).ravel()])
        count = len(levels)
        world = np.column_stack([np.tile(pts[:, 0], count), np.repeat(-levels, m), np.tile(pts[:, 1], count)])
        uv = proj.uv(world).reshape(count, m, 2)
        if not np.isfinite(uv).all():
            continue
        raster = proj.raster(uv)
        facing = 0.75 + 0.25 * float(np.dot(normals[idx].mean(0), -scene.sun_direction[[0, 2]]))
        near = float(distance[idx].min())
        color = look.hazed(np.asarray(building.color) * facing * look.ambient_land, near)
        _fill([(ids, ID_LAND), (image, tuple(float(c) for c in color))], np.vstack([raster[0], raster[1][::-1]]))
        if f * 1.2 / max(near, 1.0) < 2.0:
            continue  # windows would be under two pixels
        window = tuple(float(c) for c in look.hazed(np.asarray(building.color) * 0.4 * look.ambient_land, near))
        for k, floor in enumerate(floors):
            _fill([(image, window)], np.vstack([raster[2 + 2 * k], raster[3 + 2 * k][::-1]]))
            if look.lights_on:  # the same windows stay lit from frame to frame
                lit = (idx * 7919 + k * 104729 + building.first * 31) % 100 < 35
                middle = (uv[2 + 2 * k] + uv[3 + 2 * k]) / 2
                for (u, v), i in zip(middle[lit], idx[lit]):
                    lights.append(Light(float(u), float(v), _light_radius(proj.rig, distance[i], 0.3),
                                        _dimmed(building.window_color, look, distance[i])))


def _shade_water(image: np.ndarray, ids: np.ndarray, scene: Scene, t: float, rig: CameraRig, look: Look,
                 ego_xz: tuple[float, float], first_row: int) -> None:
    """Waves, sky reflection (Fresnel) and sun glint on the coarse grid, scaled up into water pixels."""
    H, W = ids.shape
    if first_row >= H:
        return
    s = WATER_SCALE
    us = (np.arange(0, W, s) + s / 2.0)[None, :]
    vs = (np.arange(first_row, H, s) + s / 2.0)[:, None]
    x, z = rig.water_hits(us, vs)
    # without roll the water's depth depends on the row only: per-row arrays where possible
    z = np.nan_to_num(z[:, :1], nan=1e4).astype(np.float32)
    x = np.nan_to_num(x, nan=0.0).astype(np.float32)
    footprint = s * z * z / np.float32(rig.focal_px * rig.height_m)  # metres of water per coarse cell, depth-wise
    sx = np.zeros_like(x)
    sz = np.zeros_like(x)
    waves = scene.waves
    for k, a, w, p, lam in zip(waves.wavenumbers, waves.amplitudes, waves.omegas, waves.phases, waves.wavelengths):
        phase = p - w * t + k[0] * ego_xz[0] + k[1] * ego_xz[1]  # x, z are relative to the ego (float32-safe)
        fade = np.exp(-((footprint * np.float32(2.0 / lam)) ** 2)) * np.float32(a)  # waves under ~2 cells would alias
        c = np.cos(np.float32(k[0]) * x + (np.float32(k[1]) * z + np.float32(phase))) * fade
        sx += c * np.float32(k[0])
        sz += c * np.float32(k[1])
    # surface normal (Y down, so "up" is -Y) and the viewing ray
    inv = 1.0 / np.sqrt(sx * sx + sz * sz + 1.0)
    nx, ny, nz = -sx * inv, -inv, -sz * inv
    inv_ray = 1.0 / np.sqrt(x * x + z * z + np.float32(rig.height_m ** 2))
    dx, dy, dz = x * inv_ray, np.float32(rig.height_m) * inv_ray, z * inv_ray
    dot = dx * nx + dy * ny + dz * nz
    ry = dy - 2 * dot * ny
    grazing = np.clip(1.0 + dot, 0, 1)
    fresnel = (0.02 + 0.98 * grazing * np.square(np.square(grazing)))[..., None]  # Schlick, power 5
    elevation = np.clip(ry * -1.2, 0, 1)[..., None]  # of the reflected ray: which part of the sky shows
    top, horizon = np.asarray(look.sky_top, np.float32), np.asarray(look.sky_horizon, np.float32)
    base = np.asarray(scene.water_color, np.float32) * np.float32(look.ambient_land)
    color = base + fresnel * (horizon - base + elevation * (top - horizon))
    keep = look.transmittance(z).astype(np.float32)[..., None]  # (rows, 1, 1): fog by the water's distance
    color = color * keep + np.asarray(look.haze, np.float32) * (1.0 - keep)
    sun = scene.sun_direction.astype(np.float32)
    if look.sun_strength > 0.3:  # glint of a low, clear sun
        cos_sun = (dx - 2 * dot * nx) * sun[0] + ry * sun[1] + (dz - 2 * dot * nz) * sun[2]
        glint = np.clip(cos_sun, 0, 1)
        for _ in range(7):  # power 128 by squaring: float powers are slow
            glint = np.square(glint)
        color += (glint * np.float32(255 * look.sun_strength))[..., None]
    color = np.clip(color, 0, 255).astype(np.uint8)
    band = cv2.resize(color, (W, H - first_row), interpolation=cv2.INTER_LINEAR)
    cv2.copyTo(band, (ids[first_row:] == ID_WATER).view(np.uint8), image[first_row:])


def _reflect_shore(image: np.ndarray, ids: np.ndarray, bottom: np.ndarray, top: np.ndarray, scene: Scene,
                   t: float) -> None:
    """Mirror the land into the water below the waterline, rippled and fading with depth; done in
    column strips so that only the rows near each strip's waterline are touched."""
    H, W = ids.shape
    cols = np.arange(W, dtype=np.float64) + 0.5
    order = np.argsort(bottom[:, 0])
    vb = np.interp(cols, bottom[order, 0], bottom[order, 1])
    order = np.argsort(top[:, 0])
    vt = np.interp(cols, top[order, 0], top[order, 1])
    length = np.clip(vb - vt, 0, 0.3 * H)
    ripple = (1.0 + 5.0 * scene.sea_state) * H / 1080.0
    strip = 256
    for c0 in range(0, W, strip):
        c1 = min(c0 + strip, W)
        vb_c, len_c = vb[c0:c1], length[c0:c1]
        r0 = int(np.clip(np.floor(vb_c.min()), 0, H))
        r1 = int(np.clip(np.ceil((vb_c + len_c).max()), 0, H))
        if r1 - r0 < 1:
            continue
        rows = (np.arange(r0, r1, dtype=np.float32) + 0.5)[:, None]
        col = cols[c0:c1].astype(np.float32)[None, :]
        map_x = col - 0.5 + ripple * np.sin(rows * 0.8 + (t * 3.0) + col * 0.013)
        map_y = (2 * vb_c.astype(np.float32))[None, :] - rows - 0.5
        mirrored = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        fade = (0.55 / np.maximum(len_c, 1.0)).astype(np.float32)[None, :]
        alpha = np.clip(0.55 - (rows - vb_c.astype(np.float32)[None, :]) * fade, 0.0, 0.55)
        alpha *= ids[r0:r1, c0:c1] == ID_WATER
        image[r0:r1, c0:c1] = cv2.blendLinear(image[r0:r1, c0:c1], mirrored, 1.0 - alpha, alpha)


def _draw_object(image: np.ndarray, ids: np.ndarray, obj: SceneObject, t: float, proj: _Projector,
                 look: Look, sun: np.ndarray) -> tuple[int, int, int, int] | None:
    """Visible faces of every part, far part first; returns the ROI x0, y0, x1, y1 or None."""
    H, W = ids.shape
    value = FIRST_OBJECT_ID + obj.instance
    rotation, offset = obj.transform(t)
    drawn = []
    for part in obj.model.parts:
        verts = part.vertices @ rotation + offset
        uv = proj.uv(verts)
        if not np.isfinite(uv).all():
            return None  # partly behind the camera: not drawn at all (never half-labelled)
        drawn.append((float(np.linalg.norm(verts.mean(0) - proj.camera)), part, verts, uv))
    all_uv = np.vstack([d[3] for d in drawn])
    x0, y0 = np.floor(all_uv.min(0)).astype(int)
    x1, y1 = np.ceil(all_uv.max(0)).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    if x1 <= x0 or y1 <= y0:
        return None
    keep = float(look.transmittance(float(np.linalg.norm(offset - proj.camera))))
    haze = np.asarray(look.haze, np.float64) * (1.0 - keep)
    for _, part, verts, uv in sorted(drawn, key=lambda d: -d[0]):
        normals = part.face_normals @ rotation
        centres = part.face_centres @ rotation + offset
        facing = ((proj.camera - centres) * normals).sum(1) > 0
        light = look.ambient_object + look.sun_strength * np.clip(normals @ sun, 0.0, None)
        raster = proj.raster(uv)
        base = np.asarray(part.color, np.float64)
        for face, visible, shade in zip(part.faces, facing, light):
            if visible:
                color = tuple(float(c) for c in np.minimum(base * shade, 255.0) * keep + haze)
                _fill([(image, color), (ids, value)], raster[list(face)])
    return x0, y0, x1, y1


def _reflect_object(image: np.ndarray, ids: np.ndarray, value: int, roi: tuple[int, int, int, int],
                    waterline: float) -> None:
    x0, y0, x1, _ = roi
    H = ids.shape[0]
    v = int(round(waterline))
    if not y0 < v < H:
        return
    height = min(v - y0, H - v)
    src = image[v - height:v, x0:x1][::-1]
    own = (ids[v - height:v, x0:x1] == value)[::-1]
    dst_ids = ids[v:v + height, x0:x1]
    fade = np.linspace(0.45, 0.05, height, dtype=np.float32)[:, None]
    alpha = (own & (dst_ids == ID_WATER)) * fade
    dst = image[v:v + height, x0:x1].astype(np.float32)
    dst += (src.astype(np.float32) * 0.8 - dst) * alpha[..., None]
    image[v:v + height, x0:x1] = dst.astype(np.uint8)


def _light_radius(rig: CameraRig, distance: float, size_m: float) -> float:
    """Pixels of a lamp of ``size_m`` at ``distance``, within 1 px and a small share of the image."""
    return float(np.clip(rig.focal_px * size_m / max(distance, 1.0), 1.0, rig.height / 200.0))


def _dimmed(color: tuple[int, int, int], look: Look, distance: float) -> tuple[int, int, int]:
    """A light seen through haze or fog: weaker, never hazier (lights are added, not painted)."""
    keep = float(look.transmittance(distance))
    return tuple(int(c * keep) for c in color)  # type: ignore[return-value]


def _object_lights(obj: SceneObject, t: float, proj: _Projector, look: Look) -> list[Light]:
    """Navigation lights: white masthead, green starboard, red port; buoys a yellow flash."""
    if not obj.model.lights:
        return []
    rotation, offset = obj.transform(t)
    out = []
    for local, world in zip(obj.model.lights, np.asarray(obj.model.lights) @ rotation + offset):
        uv = proj.uv(world)[0]
        if not np.isfinite(uv).all():
            continue
        dist = float(np.linalg.norm(world - proj.camera))
        side = local[0]
        color = (255, 255, 255) if side == 0 else ((60, 230, 60) if side > 0 else (60, 60, 240))
        if obj.class_name == "buoy":
            color = (80, 230, 255)
        out.append(Light(float(uv[0]), float(uv[1]), _light_radius(proj.rig, dist, 0.15), _dimmed(color, look, dist)))
    return out


def render(scene: Scene, t: float, rig: CameraRig, calib: Calibration, look: Look) -> Rendered:
    """The clean image, id map, per-object views and light sources of ``scene`` at time ``t``."""
    ego = scene.ego_xz(t)
    proj = _Projector(rig, calib, ego)
    H, W = rig.height, rig.width
    image = _sky(rig, look)
    ids = np.full((H, W), ID_SKY, np.uint8)
    lights: list[Light] = []
    bottom, top = _draw_shore(image, ids, scene, proj, look, ego, lights)
    visible_bottom = bottom[(bottom[:, 0] > -W) & (bottom[:, 0] < 2 * W)]
    first_row = int(np.clip(np.floor(np.min(visible_bottom[:, 1], initial=rig.horizon_row)), 0, H))
    _shade_water(image, ids, scene, t, rig, look, ego, first_row)
    _reflect_shore(image, ids, bottom, top, scene, t)

    cam = proj.camera
    order = sorted(scene.objects, key=lambda o: -float(np.linalg.norm(o.pose(t)[0] - np.array([cam[0], cam[2]]))))
    drawn: list[tuple[SceneObject, tuple[int, int, int, int], int, float, float]] = []
    sun = scene.sun_direction
    for obj in order:
        if obj.instance >= MAX_OBJECTS:
            raise ValueError(f"a scene may hold at most {MAX_OBJECTS} objects")
        roi = _draw_object(image, ids, obj, t, proj, look, sun)
        if roi is None:
            continue
        x0, y0, x1, y1 = roi
        value = FIRST_OBJECT_ID + obj.instance
        full = int(np.count_nonzero(ids[y0:y1, x0:x1] == value))
        position = obj.pose(t)[0]
        waterline = float(proj.uv(np.array([position[0], 0.0, position[1]]))[0, 1])
        distance = float(np.linalg.norm(np.array([position[0], 0.0, position[1]]) - cam))
        drawn.append((obj, roi, full, waterline, distance))
        if look.lights_on:
            lights.extend(_object_lights(obj, t, proj, look))

    views = []
    for obj, roi, full, waterline, distance in drawn:
        x0, y0, x1, y1 = roi
        value = FIRST_OBJECT_ID + obj.instance
        mask = (ids[y0:y1, x0:x1] == value).view(np.uint8)
        visible = int(cv2.countNonZero(mask))
        box = None
        if visible >= MIN_LABEL_PIXELS:
            bx, by, bw, bh = cv2.boundingRect(mask)
            box = np.array([x0 + bx, y0 + by, x0 + bx + bw, y0 + by + bh], np.float32)
            _reflect_object(image, ids, value, roi, waterline)
        fogged = float(look.transmittance(distance)) < DIFFICULT_TRANSMITTANCE
        difficult = visible < DIFFICULT_VISIBLE_SHARE * full or fogged
        views.append(ObjectView(obj.instance, obj.class_index, distance, full, visible, box, waterline, difficult))
    return Rendered(image, ids, views, lights)

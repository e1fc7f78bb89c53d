"""Fusion: radar clusters inside boxes give range, bearing, velocity; the water plane stands in
without radar; hand-made clutter and the synthetic world's known objects check both."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge_runtime.perception.fusion import FusionConfig, RadarScene, densest_cluster, fuse
from edge_runtime.perception.geometry import CameraGeometry
from edge_runtime.synth.camera import CameraRig
from edge_runtime.synth.conditions import Conditions
from edge_runtime.synth.effects import look_for
from edge_runtime.synth.radar import RadarSpec, measure
from edge_runtime.synth.render import Rendered, render
from edge_runtime.synth.scene import Scene, SceneObject, sample_shore, sample_waves
from edge_runtime.synth.shapes import build_model
from edge_runtime.waterscenes.schema import DETECTION_CLASSES, RadarPoints

W, H = 640, 360
OFFSET = (0.05, 0.18, 0.10)
GEOMETRY = CameraGeometry.from_mounting((W, H), 64.0, 1.4, 2.0, OFFSET)
CONFIG = FusionConfig()


def _radar_points(body: np.ndarray, doppler: np.ndarray) -> RadarPoints:
    """Body-frame points (N, 3) as a radar would report them (radar frame, no u, v)."""
    level = np.column_stack([body[:, 1], body[:, 2] + GEOMETRY.height_m, body[:, 0]])
    xyz = level - np.asarray(OFFSET)  # the radar is level, OFFSET from the camera
    rng = np.linalg.norm(xyz, axis=1)
    elevation = np.degrees(np.arctan2(-xyz[:, 1], np.hypot(xyz[:, 0], xyz[:, 2])))
    return RadarPoints.from_columns(timestamp=np.zeros(len(xyz)), range=rng, doppler=doppler,
                                    azimuth=np.degrees(np.arctan2(xyz[:, 0], xyz[:, 2])), elevation=elevation,
                                    power=np.full(len(xyz), 20.0), x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2])


def _box_of(x: tuple[float, float], y: tuple[float, float], top_m: float) -> tuple[float, float, float, float]:
    """The pixel box around a body-frame block from the water up to ``top_m``."""
    corners = np.array([[a, b, c] for a in x for b in y for c in (0.0, -top_m)])
    uv = GEOMETRY.body_to_pixels(corners[:, 0], corners[:, 1], corners[:, 2])
    return float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max())


def _clutter_case(seed: int) -> tuple[RadarPoints, tuple[float, float, float, float]]:
    """A boat 2 x 2 x 2 m centred at (40, 5) closing at 3 m/s, with everything a box also catches."""
    rng = np.random.default_rng(seed)
    n = 25
    boat = np.column_stack([rng.uniform(39, 41, n), rng.uniform(4, 6, n), -rng.uniform(0.4, 2.0, n)])
    bearing = math.atan2(5, 40)
    r = rng.uniform(10, 80, 40)  # sea clutter on the surface along the line of sight
    sea = np.column_stack([r * math.cos(bearing), r * math.sin(bearing), rng.normal(0, 0.05, 40)])
    ghosts = boat[:10] * [1, 1, -1]  # mirrored below the water
    r = np.array([15.0, 60.0, 75.0])  # lone false alarms above the water
    alarms = np.column_stack([r * math.cos(bearing), r * math.sin(bearing), -np.ones(3)])
    r = rng.uniform(88, 96, 8)  # a shore behind, sparser than the boat
    shore = np.column_stack([r * math.cos(bearing), r * math.sin(bearing), -rng.uniform(1, 6, 8)])
    body = np.vstack([boat, sea, ghosts, alarms, shore])
    doppler = np.concatenate([np.full(n, -3.0) + rng.normal(0, 0.05, n), rng.normal(0, 0.3, 40),
                              np.full(10, -3.0), rng.normal(0, 3, 3), np.zeros(8)])
    return _radar_points(body, doppler), _box_of((39, 41), (4, 6), 2.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cluster_recovers_range_and_bearing_amid_clutter(seed: int) -> None:
    points, box = _clutter_case(seed)
    scene = RadarScene.build(points, GEOMETRY, CONFIG)
    (det,) = fuse(np.array([box]), np.array([0.9]), np.array([4]), DETECTION_CLASSES, scene, GEOMETRY, CONFIG)
    assert det.range_source == "radar" and det.class_name == "boat"
    assert det.range_m == pytest.approx(math.hypot(40, 5), abs=0.6)
    assert det.bearing_deg == pytest.approx(math.degrees(math.atan2(5, 40)), abs=0.6)
    assert det.radial_velocity_mps == pytest.approx(-3.0, abs=0.1)
    assert det.elevation_deg is not None and abs(det.elevation_deg) < 2.0  # the radar is 1.2 m up
    assert 20 <= det.radar_points <= 27  # the boat's returns, not the clutter's
    # the naive answer (mean range of everything in the box) is far off: the case is a real test
    u, v = scene.uv.T
    in_box = (u >= box[0]) & (u < box[2]) & (v >= box[1]) & (v < box[3])
    assert abs(np.hypot(*scene.body[in_box, :2].T).mean() - math.hypot(40, 5)) > 5


def test_ties_go_to_the_nearest_mode_and_lone_returns_are_noise() -> None:
    assert sorted(densest_cluster(np.array([10.0, 10.5, 50.0, 50.5]), 1.0, 2)) == [0, 1]
    assert densest_cluster(np.array([10.0, 30.0, 50.0]), 1.0, 2) is None
    assert densest_cluster(np.array([]), 1.0, 1) is None


def test_a_lone_return_falls_back_to_the_water_plane() -> None:
    box = _box_of((29, 31), (-2, 0), 1.5)
    points = _radar_points(np.array([[30.0, -1.0, -1.0]]), np.array([0.0]))
    scene = RadarScene.build(points, GEOMETRY, CONFIG)
    (det,) = fuse(np.array([box]), np.array([0.5]), np.array([1]), DETECTION_CLASSES, scene, GEOMETRY, CONFIG)
    assert det.range_source == "water_plane" and det.radar_points == 0
    # the bottom edge is the near waterline (x = 29 m) at the box's centre column
    assert det.range_m == pytest.approx(29.0, rel=0.03)
    assert det.radial_velocity_mps is None and det.elevation_deg is None


def test_a_box_above_the_horizon_gets_no_position() -> None:
    horizon = H / 2 - GEOMETRY.focal_px * math.tan(math.radians(2.0))
    box = (100.0, horizon - 40, 140.0, horizon - 5)
    (det,) = fuse(np.array([box]), np.array([0.5]), np.array([2]), DETECTION_CLASSES, None, GEOMETRY, CONFIG)
    assert det.range_source == "none"
    assert (det.range_m, det.bearing_deg, det.position_body_m) == (None, None, None)


# --------------------------------------------------------------------------- the synthetic world

BOATS = {0: (-10.0, 40.0), 1: (12.0, 25.0), 2: (0.0, 15.0), 3: (18.0, 75.0)}  # world (X right, Z forward)


def boats_scene() -> tuple[Scene, Rendered, RadarPoints]:
    """Four still, broadside boats at known places on a lake (the box bottom is the near side's
    waterline), rendered and measured by the synthetic camera and radar."""
    rig = CameraRig(W, H, 64.0, 1.4, 2.0, OFFSET)
    objects = []
    for instance, xz in BOATS.items():
        model = build_model("boat", np.random.default_rng(instance))
        objects.append(SceneObject(instance, DETECTION_CLASSES.index("boat"), model, np.array(xz), np.zeros(2),
                                   math.pi / 2))
    rng = np.random.default_rng(5)
    scene = Scene(sample_shore("lake", rng), objects, 0.0, sample_waves(rng, 0.2), 0.2, np.array([0.0, -0.7, 0.7]),
                  (100.0, 90.0, 60.0))
    calib = rig.calibration()
    rendered = render(scene, 0.0, rig, calib, look_for(Conditions()))
    return scene, rendered, measure(scene, 0.0, 0.0, rig, calib, RadarSpec(), np.random.default_rng(1))


@pytest.fixture(scope="module")
def synthetic() -> tuple[Scene, dict[int, np.ndarray], RadarPoints]:
    scene, rendered, radar = boats_scene()
    return scene, rendered.instance_boxes(), radar


def _truth(scene: Scene, instance: int) -> tuple[float, float, float]:
    """(range, bearing, half beam) of an object's centre in the body frame (camera above X = Z = 0)."""
    obj = scene.objects[instance]
    x_right, z_forward = BOATS[instance]
    return math.hypot(x_right, z_forward), math.degrees(math.atan2(x_right, z_forward)), obj.model.beam / 2


def test_water_plane_range_from_the_box_bottom_matches_known_distances(synthetic) -> None:
    scene, boxes, _ = synthetic
    assert sorted(boxes) == sorted(BOATS)
    ids = sorted(boxes)
    dets = fuse(np.array([boxes[i] for i in ids]), np.ones(len(ids)), np.full(len(ids), 4), DETECTION_CLASSES,
                None, GEOMETRY, CONFIG)
    for instance, det in zip(ids, dets):
        distance, bearing, half_beam = _truth(scene, instance)
        assert det.range_source == "water_plane"
        # the waterline seen is the near side: at most half a beam nearer than the centre, plus
        # a pixel of the box edge (which grows with the square of the distance)
        pixel_m = distance**2 / (GEOMETRY.focal_px * GEOMETRY.height_m)
        assert distance - half_beam - pixel_m - 0.3 <= det.range_m <= distance + pixel_m + 0.3, instance
        assert det.bearing_deg == pytest.approx(bearing, abs=2.0)


def test_synthetic_radar_ranges_every_boat_despite_its_clutter(synthetic) -> None:
    scene, boxes, radar = synthetic
    assert (radar["label"] < 0).sum() > 50  # clutter, ghosts, shore and false alarms are there
    ids = sorted(boxes)
    radar_scene = RadarScene.build(radar, GEOMETRY, CONFIG)
    dets = fuse(np.array([boxes[i] for i in ids]), np.ones(len(ids)), np.full(len(ids), 4), DETECTION_CLASSES,
                radar_scene, GEOMETRY, CONFIG)
    for instance, det in zip(ids, dets):
        distance, bearing, half_beam = _truth(scene, instance)
        assert det.range_source == "radar", instance
        assert det.range_m == pytest.approx(distance, abs=half_beam + 0.5), instance
        assert det.bearing_deg == pytest.approx(bearing, abs=2.0), instance
        assert det.radial_velocity_mps == pytest.approx(0.0, abs=0.3)  # the boats and the ego are still

"""The synthetic sensor world: determinism, radar columns and physics, labels that match the
pixels, conditions that hurt the camera and not the radar, time-consistent sequences."""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge_runtime.preprocess.projection import project_to_image
from edge_runtime.synth.camera import CameraRig
from edge_runtime.synth.conditions import parse_condition_names
from edge_runtime.synth.radar import RadarSpec, accumulate, measure
from edge_runtime.synth.scene import Scene, SceneObject, sample_shore, sample_waves
from edge_runtime.synth.shapes import build_model
from edge_runtime.synth.world import SynthConfig, SyntheticWorld
from edge_runtime.waterscenes.schema import (
    DETECTION_CLASSES, RADAR_COLUMNS, SEMANTIC_CLASSES, SEMANTIC_IGNORE, RadarPoints, Sample,
)

W, H = 320, 180
WATER = SEMANTIC_CLASSES.index("water")
CLEAR_DAY = ("daytime", "normal", "sunny", "clear", "river")


def world(seed: int = 0, conditions: tuple[str, ...] | None = None, **kw) -> SyntheticWorld:
    return SyntheticWorld(SynthConfig(width=W, height=H, seed=seed, conditions=conditions, **kw))


@pytest.fixture(scope="module")
def frames() -> list[Sample]:
    w = world(seed=11)
    return [w.frame(i) for i in range(16)]


def test_same_seed_same_frame_whatever_came_before() -> None:
    a = world(seed=3).frame(5)
    w = world(seed=3)
    w.frame(2)
    b = w.frame(5)
    assert np.array_equal(a.image, b.image)
    assert np.array_equal(a.radar.data, b.radar.data, equal_nan=True)
    assert np.array_equal(a.radar_accumulated[5].data, b.radar_accumulated[5].data, equal_nan=True)
    assert np.array_equal(a.semantic, b.semantic) and np.array_equal(a.boxes.xyxy, b.boxes.xyxy)
    assert a.conditions == b.conditions and a.frame_id == b.frame_id == "00006"


def test_other_seed_or_index_other_frame() -> None:
    a, b, c = world(seed=3).frame(5), world(seed=4).frame(5), world(seed=3).frame(6)
    assert not np.array_equal(a.image, b.image)
    assert not np.array_equal(a.image, c.image)
    assert len(a.radar) != len(b.radar) or not np.array_equal(a.radar.data, b.radar.data, equal_nan=True)


def test_frame_shapes_and_calibration(frames: list[Sample]) -> None:
    rig = CameraRig(W, H)
    for s in frames:
        assert s.image.shape == (H, W, 3) and s.image.dtype == np.uint8
        for mask in (s.semantic, s.free_space, s.waterline):
            assert mask.shape == (H, W) and mask.dtype == np.uint8
        T = s.calib.T_camera_radar
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) and np.allclose(T[3], [0, 0, 0, 1])
        assert 0 < np.linalg.norm(T[:3, 3]) < 0.5  # radar mounted close to the camera
        assert np.allclose(s.calib.P[:, :3], rig.K) and np.allclose(s.calib.P[:, 3], 0)


def test_rig_is_the_runtime_geometry_of_its_mounting() -> None:
    """The synthetic camera (the runtime's CameraGeometry underneath): a pinhole of the given field of
    view, pitched down, whose water points project back onto their own pixels."""
    rig = CameraRig(W, H, hfov_deg=60.0, height_m=2.0, pitch_deg=5.0)
    focal = W / 2 / math.tan(math.radians(30.0))
    assert np.allclose(rig.calibration().P, [[focal, 0, W / 2, 0], [0, focal, H / 2, 0], [0, 0, 1, 0]])
    c, s = math.cos(math.radians(5.0)), math.sin(math.radians(5.0))
    R = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    assert np.allclose(rig.calibration().T_camera_radar[:3, :3], R)
    assert np.allclose(rig.calibration().T_camera_radar[:3, 3], R @ np.array(rig.radar_offset_m))
    u, v = np.array([10.5, 160.0, 300.0]), np.array([170.5, 120.0, rig.horizon_row + 2.0])
    x, z = rig.water_hits(u, v)
    assert np.all(z > 0) and z[2] > 200.0  # forward; just below the horizon is far away
    uvw = rig.K @ (R @ np.stack([x, np.full(3, 2.0), z]))  # on the water: 2 m below the camera
    assert np.allclose(uvw[:2] / uvw[2], [u, v])
    above = rig.water_hits(np.array([160.0]), np.array([rig.horizon_row - 0.5]))
    assert np.isnan(above[0]).all() and np.isnan(above[1]).all()


def test_every_radar_column_finite_and_consistent(frames: list[Sample]) -> None:
    counts = []
    for s in frames:
        r = s.radar
        assert r.columns[: len(RADAR_COLUMNS)] == RADAR_COLUMNS
        assert np.isfinite(r.data).all()
        counts.append(len(r))
        xyz = np.stack([r["x"], r["y"], r["z"]], 1)
        assert np.allclose(np.linalg.norm(xyz, axis=1), r["range"])
        assert np.allclose(np.degrees(np.arctan2(r["x"], r["z"])), r["azimuth"])
        assert np.allclose(np.degrees(np.arctan2(-r["y"], np.hypot(r["x"], r["z"]))), r["elevation"])
        uv, _ = project_to_image(s.calib, xyz)
        assert np.allclose(uv, np.stack([r["u"], r["v"]], 1))
        assert np.allclose(r["comp_height"], CameraRig(W, H).radar_height_m - r["y"])
        labels, instances = r["label"], r["instance"]
        assert set(np.unique(labels)) <= set(range(-1, len(DETECTION_CLASSES)))
        assert np.array_equal(labels < 0, instances < 0)
        assert (r["timestamp"] == s.timestamp).all()
        assert (r["range"] > 0).all() and (r["range"] < RadarSpec().max_range_m).all()
    assert 100 <= np.median(counts) <= 1000  # a few hundred points a frame


def test_object_returns_project_inside_a_box_of_their_class(frames: list[Sample]) -> None:
    checked = 0
    for s in frames:
        r = s.radar
        u, v, labels = r["u"], r["v"], r["label"].astype(int)
        in_image = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (labels >= 0)
        for ui, vi, label in zip(u[in_image], v[in_image], labels[in_image]):
            boxes = s.boxes.xyxy[s.boxes.classes == label]
            assert ((boxes[:, 0] <= ui) & (ui <= boxes[:, 2]) & (boxes[:, 1] <= vi) & (vi <= boxes[:, 3])).any()
            checked += 1
        # and the objects are seen: most labelled objects have returns
    assert checked > 100


def test_boxes_are_tight_around_their_pixels(frames: list[Sample]) -> None:
    for s in frames:
        assert set(np.unique(s.semantic)) <= set(range(len(SEMANTIC_CLASSES))) | {SEMANTIC_IGNORE}
        for (x1, y1, x2, y2), c in zip(s.boxes.xyxy.astype(int), s.boxes.classes):
            assert 0 <= x1 < x2 <= W and 0 <= y1 < y2 <= H
            own = s.semantic[y1:y2, x1:x2] == SEMANTIC_CLASSES.index(DETECTION_CLASSES[c])
            # the class fills each edge row/column of the box: it is the pixels' bounding box
            assert own[0].any() and own[-1].any() and own[:, 0].any() and own[:, -1].any()


def test_masks_agree(frames: list[Sample]) -> None:
    for s in frames:
        assert np.array_equal(s.free_space, (s.semantic == WATER).astype(np.uint8))
        assert set(np.unique(s.waterline)) <= {0, 1} and s.waterline.any()
        # the waterline band touches water and something that is not water
        band = s.waterline.astype(bool)
        assert s.free_space[band].any() and (s.free_space[band] == 0).any()
        assert s.free_space[-1].mean() > 0.3  # the bottom of the image is mostly water


def test_all_seven_classes_appear_in_a_few_frames(frames: list[Sample]) -> None:
    seen = {int(c) for s in frames for c in s.boxes.classes}
    assert seen == set(range(len(DETECTION_CLASSES)))


def test_accumulated_radar(frames: list[Sample]) -> None:
    for s in frames:
        one, three, five = len(s.radar), len(s.radar_accumulated[3]), len(s.radar_accumulated[5])
        assert one < three < five
        stamps = np.unique(s.radar_accumulated[5]["timestamp"])
        assert len(stamps) == 5 and stamps.max() == s.timestamp


def test_accumulation_compensates_ego_motion() -> None:
    rig, scene = CameraRig(W, H), _scene([])
    scene.ego_speed = 2.0
    calib = rig.calibration()
    point = RadarPoints.from_columns(timestamp=np.zeros(1), x=np.array([1.0]), y=np.array([0.5]), z=np.array([30.0]))
    stacked = accumulate([point, point], [0.2, 0.0], scene, rig, calib)
    # 0.2 s earlier the radar was 0.4 m behind: the same fixed point is 0.4 m nearer now
    assert np.allclose(stacked["z"], [30.0, 29.6])
    assert np.allclose(stacked["range"], np.linalg.norm([[1, 0.5, 30.0], [1, 0.5, 29.6]], axis=1))
    expected_uv = project_to_image(calib, np.array([[1, 0.5, 29.6]]))[0]
    assert np.allclose(np.stack([stacked["u"], stacked["v"]], 1)[1], expected_uv)


def _scene(objects: list[SceneObject]) -> Scene:
    rng = np.random.default_rng(5)
    return Scene(sample_shore("lake", rng), objects, 0.0, sample_waves(rng, 0.2), 0.2, np.array([0.0, -0.7, 0.7]),
                 (100.0, 90.0, 60.0))


def _boat(instance: int, xz: tuple[float, float], velocity: tuple[float, float]) -> SceneObject:
    model = build_model("boat", np.random.default_rng(instance))
    heading = math.atan2(velocity[0], velocity[1])
    return SceneObject(instance, DETECTION_CLASSES.index("boat"), model, np.array(xz), np.array(velocity), heading)


@pytest.mark.parametrize("ego_speed", [0.0, 3.0])
def test_doppler_follows_radial_motion(ego_speed: float) -> None:
    rig = CameraRig(W, H)
    # well apart in azimuth, so that none hides another
    scene = _scene([_boat(0, (-10.0, 40.0), (0.0, -5.0)), _boat(1, (12.0, 45.0), (0.0, 4.0)),
                    _boat(2, (0.0, 25.0), (0.0, 0.0))])
    scene.ego_speed = ego_speed
    r = measure(scene, 0.0, 0.0, rig, rig.calibration(), RadarSpec(), np.random.default_rng(1))
    inst = r["instance"]
    approaching, receding, still = (inst == 0), (inst == 1), (inst == 2)
    assert approaching.sum() > 5 and receding.sum() > 5 and still.sum() > 5
    # comp_velocity is the object's own radial speed: about -5, +4 and 0 m/s
    assert np.median(r["comp_velocity"][approaching]) == pytest.approx(-5.0, abs=0.5)
    assert np.median(r["comp_velocity"][receding]) == pytest.approx(4.0, abs=0.5)
    assert np.median(r["comp_velocity"][still]) == pytest.approx(0.0, abs=0.2)
    # doppler is relative to the moving radar: the ego's speed comes off every radial speed
    assert np.median(r["doppler"][approaching]) < -4.5
    assert np.median(r["doppler"][still]) == pytest.approx(-ego_speed, abs=0.3)
    assert np.median(r["doppler"][receding]) == pytest.approx(4.0 - ego_speed, abs=0.5)


def _pair(a: tuple[str, ...], b: tuple[str, ...], index: int = 2) -> tuple[Sample, Sample]:
    return world(seed=21, conditions=a).frame(index), world(seed=21, conditions=b).frame(index)


def test_night_darkens_the_camera_but_not_the_radar() -> None:
    day, night = _pair(CLEAR_DAY, ("night", "normal", "sunny", "clear", "river"))
    assert day.conditions["time"] == "daytime" and night.conditions["time"] == "night"
    assert night.image.mean() < 0.3 * day.image.mean()
    assert np.array_equal(day.radar.data, night.radar.data)  # same scene, same returns
    assert np.array_equal(day.boxes.xyxy, night.boxes.xyxy) and np.array_equal(day.semantic, night.semantic)


def test_fog_dim_and_droplets_degrade_the_camera_not_the_radar() -> None:
    clear = world(seed=21, conditions=CLEAR_DAY).frame(2)
    variant = {
        "fog": world(seed=21, conditions=("daytime", "normal", "sunny", "fog", "river")).frame(2),
        "droplets": world(seed=21, conditions=("daytime", "normal", "sunny", "droplets", "river")).frame(2),
        "dim": world(seed=21, conditions=("daytime", "dim", "sunny", "clear", "river")).frame(2),
    }
    for sample in variant.values():
        assert np.array_equal(clear.radar.data, sample.radar.data)  # same scene, same returns
        assert np.array_equal(clear.semantic, sample.semantic)
    assert float(variant["fog"].conditions["fog"]) > 0 and variant["droplets"].conditions["droplets"] == "1"
    grey = lambda s: s.image.astype(np.float64).mean(2)  # noqa: E731
    edges = lambda s: np.abs(np.diff(grey(s), axis=1)).mean() + np.abs(np.diff(grey(s), axis=0)).mean()  # noqa: E731
    assert edges(variant["fog"]) < 0.8 * edges(clear)  # haze: weaker edges, lower contrast
    assert variant["dim"].image.mean() < 0.8 * clear.image.mean()
    # droplets: blurred blobs over part of the image, the rest untouched
    changed = np.abs(grey(variant["droplets"]) - grey(clear)) > 8
    assert 0.01 < changed.mean() < 0.5


def test_fog_makes_far_objects_difficult_but_keeps_their_labels() -> None:
    more = 0
    for index in range(6):
        clear = world(seed=8, conditions=CLEAR_DAY).frame(index)
        fog = world(seed=8, conditions=("daytime", "normal", "sunny", "fog", "river")).frame(index)
        assert np.array_equal(clear.boxes.xyxy, fog.boxes.xyxy)
        assert (fog.boxes.difficult >= clear.boxes.difficult).all()
        more += int(fog.boxes.difficult.sum() - clear.boxes.difficult.sum())
    assert more > 0


def test_rain_adds_streaks_and_a_little_radar_clutter() -> None:
    dry, wet = _pair(CLEAR_DAY, ("daytime", "normal", "rainy", "clear", "river"), index=4)
    assert wet.conditions["rain"] != "0" and dry.conditions["rain"] == "0"
    objects = lambda s: int((s.radar["label"] >= 0).sum())  # noqa: E731
    assert abs(objects(wet) - objects(dry)) <= 0.25 * objects(dry) + 3  # the objects look the same to the radar
    near_clutter = lambda s: int(((s.radar["label"] < 0) & (s.radar["range"] < 25)).sum())  # noqa: E731
    assert near_clutter(wet) > near_clutter(dry)


def test_conditions_are_recorded_and_restricted() -> None:
    w = world(seed=2, conditions=("night", "fog", "canal"))
    for i in range(3):
        c = w.frame(i).conditions
        assert set(c) == {"time", "lighting", "weather", "waterway", "fog", "rain", "droplets"}
        assert all(isinstance(v, str) for v in c.values())
        assert c["time"] == "night" and c["waterway"] == "canal" and float(c["fog"]) > 0
    with pytest.raises(ValueError, match="unknown condition 'nite'.*night"):
        SynthConfig(conditions=("nite",))
    assert parse_condition_names(["Rain", "dusk"]) == {"weather": ("rainy",), "time": ("nightfall",)}


def test_sequence_rates_order_and_smooth_motion() -> None:
    events = list(world(seed=4).sequence(1.0))
    camera = [e for e in events if e.kind == "camera"]
    radar = [e for e in events if e.kind == "radar"]
    assert len(camera) == 30 and len(radar) == 15
    stamps = [e.timestamp for e in events]
    assert stamps == sorted(stamps)
    for stream, hz in ((camera, 30.0), (radar, 15.0)):
        t = np.array([e.timestamp for e in stream])
        assert np.allclose(np.diff(t), 1.0 / hz, atol=1e-6)
        assert [e.sequence for e in stream] == list(range(len(stream)))
    assert all(e.image is not None and e.sample is not None and e.radar is None for e in camera)
    assert all(e.radar is not None and e.image is None and e.sample is None for e in radar)
    assert all((e.radar["timestamp"] == e.timestamp).all() for e in radar)
    # smooth: consecutive images differ far less than two independent scenes
    step = np.abs(camera[1].image.astype(np.int16) - camera[0].image).mean()
    other = np.abs(world(seed=5).frame(0).image.astype(np.int16) - camera[0].image).mean()
    assert step < 0.5 * other
    # boxes move a little from frame to frame: each has a box of its class nearby in the frame before
    for before, after in zip(camera, camera[1:]):
        old, new = before.sample.boxes, after.sample.boxes
        for box, c in zip(new.xyxy, new.classes):
            same = old.xyxy[old.classes == c]
            if len(same):
                assert np.abs(same - box).max(axis=1).min() < 0.1 * W
    # the camera frame carries the newest radar frame and its accumulation
    sample = camera[-1].sample
    assert sample.radar["timestamp"].max() <= camera[-1].timestamp
    assert len(np.unique(sample.radar_accumulated[5]["timestamp"])) == 5


def test_sequence_other_rates_and_determinism() -> None:
    def stream() -> list[tuple[str, float, int]]:
        events = world(seed=6, camera_hz=20.0, radar_hz=10.0).sequence(0.5)
        return [(e.kind, e.timestamp, len(e.radar) if e.radar else -1) for e in events]

    first, again = stream(), stream()
    assert first == again
    assert sum(k == "camera" for k, _, _ in first) == 10 and sum(k == "radar" for k, _, _ in first) == 5


def test_live_scene_gives_the_sequence_frames_one_by_one() -> None:
    """The live sim driver's frames (``live``): the sequence's images and radar frames, on demand."""
    labelled = list(world(seed=7).sequence(0.4))
    live = world(seed=7).live(0.4)
    assert (live.camera_frames, live.radar_frames) == (12, 6)
    for event in labelled:
        if event.kind == "camera":
            assert event.timestamp == live.t0 + live.camera_time(event.sequence)
            assert np.array_equal(event.image, live.image(event.sequence))
        else:
            assert event.timestamp == live.t0 + live.radar_time(event.sequence)
            assert np.array_equal(event.radar.data, live.radar(event.sequence).data)


def test_bad_configuration_is_explained() -> None:
    with pytest.raises(ValueError, match="radar_hz"):
        SynthConfig(radar_hz=0)
    with pytest.raises(ValueError, match="too small"):
        SyntheticWorld(SynthConfig(width=8, height=8))
    with pytest.raises(ValueError, match="duration_s"):
        next(world().sequence(0))
    with pytest.raises(ValueError, match="index"):
        world().frame(-1)

"""The Foxglove view of the runtime's messages: each conversion, encoded by foxglove-sdk and decoded
back with the schema's own protobuf decoder (what Foxglove and Lichtblick do), says what the
runtime's message said: boxes where the detections are, obstacles where the body frame puts them,
the grid's cells in the right places, sensors where the mounting puts them."""

from __future__ import annotations

import json
import math

import numpy as np
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory

from edge_runtime.dashboards.foxglove_view import (
    Mounting,
    grid_message,
    image_annotations,
    location_fixes,
    point_cloud,
    quaternion,
    scene_update,
    transforms,
)
from edge_runtime.interfaces.messages import Detection, DetectionsMsg, GridMsg, TimeStamp, VesselPose
from edge_runtime.recording.reader import radar_points
from edge_runtime.waterscenes.schema import RADAR_COLUMNS, RadarPoints

MOUNTING = Mounting(width=640, height=360, hfov_deg=64.0, height_m=1.4, pitch_deg=2.0)


def decoded(message):
    """Encode with the SDK, decode with the protobuf schema it declares."""
    schema = type(message).get_schema()
    assert schema.encoding == "protobuf"
    record = Schema(id=1, name=schema.name, encoding=schema.encoding, data=schema.data)  # as a file holds it
    return DecoderFactory().decoder_for("protobuf", record)(message.encode())


def detections_msg(pose: VesselPose | None = None) -> DetectionsMsg:
    near = Detection(4, "boat", 0.91, (100.0, 150.0, 220.0, 210.0), 12.5, -6.0, -1.0, 0.5, (12.43, -1.31), "radar", 7,
                     lat=52.0001, lon=4.0002)
    far = Detection(1, "buoy", 0.55, (400.0, 170.0, 410.0, 190.0), 48.0, 10.0, None, None, (47.27, 8.33),
                    "water_plane", 0)
    unranged = Detection(2, "pier", 0.4, (0.0, 100.0, 50.0, 200.0))
    return DetectionsMsg(7, TimeStamp(123, 1_797_000_000_123_456_789), 7, [6], {"total": 80.0}, ["radar_lost"],
                         [near, far, unranged], pose)


def rotation(q) -> np.ndarray:
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_boxes_become_image_annotations_in_the_image_pixels() -> None:
    out = decoded(image_annotations(detections_msg(), scale=0.5))  # a preview half the camera's width
    assert len(out.points) == len(out.texts) == 3
    first = out.points[0]
    assert [(p.x, p.y) for p in first.points] == [(50.0, 75.0), (110.0, 75.0), (110.0, 105.0), (50.0, 105.0)]
    assert first.outline_color.r == 1.0 and first.outline_color.g < 0.5  # nearer than 20 m: red
    assert out.points[1].outline_color.g > 0.5  # farther: amber
    assert [t.text for t in out.texts] == ["boat 0.91 12 m radar", "buoy 0.55 48 m water_plane", "pier 0.40 no range"]
    assert out.points[0].timestamp.seconds == 1_797_000_000 and out.points[0].timestamp.nanos == 123_456_789


def test_obstacles_are_placed_in_the_body_frame_and_replace_the_previous_set() -> None:
    out = decoded(scene_update(detections_msg()))
    assert len(out.deletions) == 1 and out.deletions[0].type == 1  # ALL: the previous frame's obstacles go
    assert [e.frame_id for e in out.entities] == ["body", "body"]  # the unranged pier has no place
    cube = out.entities[0].cubes[0]
    assert (cube.pose.position.x, cube.pose.position.y) == (12.43, -1.31)
    assert cube.pose.position.z < 0  # z down: above the water
    assert out.entities[1].texts[0].text == "buoy 0.55 48 m water_plane"


def test_grid_cells_land_where_the_runtime_says_they_are() -> None:
    cells = np.zeros((6, 4), np.uint8)  # rows: x forward from 2 m, columns: y from -1 m, 0.5 m cells
    cells[5, 0] = 2  # the farthest row, leftmost column: x in [4.5, 5), y in [-1, -0.5)
    cells[0, 3] = 1
    grid = GridMsg(3, TimeStamp(1, 2), 0.5, 2.0, 5.0, -1.0, 1.0, cells)
    out = decoded(grid_message(grid))
    assert out.frame_id == "body" and out.column_count == 4 and out.cell_stride == 5 and out.row_stride == 20
    assert [f.name for f in out.fields] == ["state", "red", "green", "blue", "alpha"]
    data = np.frombuffer(out.data, np.uint8).reshape(6, 4, 5)
    assert np.array_equal(data[..., 0], cells)
    assert tuple(data[5, 0, 1:]) == (255, 40, 40, 220)  # occupied: red
    # Foxglove places cell (column i, row j) at pose (origin + R (i, j, 0) cell_size): check with cell (0, 5)
    R = rotation(out.pose.orientation)
    corner = np.array([out.pose.position.x, out.pose.position.y, out.pose.position.z]) + R @ np.array([0, 5 * 0.5, 0])
    assert np.allclose(corner, [4.5, -1.0, 0.0])
    assert np.isclose(np.linalg.det(R), 1.0)


def test_frames_put_the_camera_above_the_water_looking_forward_and_down() -> None:
    tf = {t.child_frame_id: t for t in decoded(transforms(MOUNTING, 10)).transforms}
    assert set(tf) == {"body", "camera", "radar"} and tf["camera"].parent_frame_id == "body"
    assert tf["camera"].translation.z == -1.4  # body z is down
    optical_axis = rotation(tf["camera"].rotation) @ np.array([0, 0, 1.0])  # camera z in body axes
    assert optical_axis[0] > 0.99 and np.isclose(optical_axis[2], math.sin(math.radians(2.0)))  # forward, 2 deg down
    image_right = rotation(tf["camera"].rotation) @ np.array([1.0, 0, 0])
    assert np.allclose(image_right, [0, 1, 0])  # image x runs along body y (right)
    assert np.allclose(rotation(tf["body"].rotation) @ np.array([0, 0, 1.0]), [0, 0, -1])  # vessel z up = body -z


def test_quaternion_of_a_half_turn_is_exact() -> None:
    half_turn = np.diag([1.0, -1.0, -1.0])
    assert np.allclose(rotation(decoded(quaternion(half_turn))), half_turn)


def test_vessel_and_obstacles_get_location_fixes_only_with_a_position() -> None:
    vessel, obstacles = location_fixes(detections_msg())  # no pose from the autopilot: no vessel fix
    assert vessel is None and len(obstacles) == 1
    vessel, obstacles = location_fixes(detections_msg(VesselPose(lat_deg=52.0, lon_deg=4.0, heading_deg=90.0)))
    fix = decoded(vessel)
    assert (fix.latitude, fix.longitude, fix.heading) == (52.0, 4.0, 90.0)
    assert [(decoded(o).latitude, decoded(o).longitude, decoded(o).frame_id) for o in obstacles] == [
        (52.0001, 4.0002, "boat")]


def test_radar_points_round_trip_losslessly() -> None:
    rng = np.random.default_rng(0)
    points = RadarPoints(rng.normal(size=(17, len(RADAR_COLUMNS))), RADAR_COLUMNS)
    back = radar_points(decoded(point_cloud(points, 5)))
    assert back.columns == points.columns and np.array_equal(back.data, points.data)
    assert json.dumps(list(back.columns))  # plain names, as WaterScenes has them

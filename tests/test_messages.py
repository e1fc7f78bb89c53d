"""Messages round-trip exactly, and decoders refuse damaged input naming the field or byte offset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from edge_runtime import topics
from edge_runtime.interfaces import messages
from edge_runtime.interfaces.messages import (
    FREE,
    GRID_HEADER,
    OCCUPIED,
    UNKNOWN,
    ComponentStatus,
    Detection,
    DetectionsMsg,
    GridMsg,
    InfoMsg,
    MessageError,
    StatusMsg,
    TimeStamp,
    VesselPose,
)
from edge_runtime.interfaces.pose import PoseRecord, body_to_latlon

DOC = Path(__file__).resolve().parents[1] / "docs" / "interfaces.md"


def _detections() -> DetectionsMsg:
    return DetectionsMsg(
        seq=7, stamp=TimeStamp(123_456_789, 1_700_000_000_000_000_000), camera_seq=41, radar_seqs=[19, 20, 21],
        latency_ms={"inference": 38.5, "total": 61.25}, degraded=["radar_lost"],
        detections=[
            Detection(4, "boat", 0.81, (10.0, 20.5, 110.0, 90.0), 35.2, -4.5, -1.25, 1.5, (35.09, -2.76), "radar", 9),
            Detection(1, "buoy", 0.4, (300.0, 200.0, 310.0, 215.0), 12.0, 3.0, None, None, (11.98, 0.63),
                      "water_plane", 0),
            Detection(0, "pier", 0.3, (0.0, 0.0, 5.0, 5.0)),
        ],
    )


def _grid() -> GridMsg:
    cells = np.random.default_rng(0).integers(0, 3, (200, 200)).astype(np.uint8)
    return GridMsg(3, TimeStamp(5, 6), 0.5, 0.0, 100.0, -50.0, 50.0, cells)


def test_detections_round_trip_and_json_shape() -> None:
    msg = _detections()
    payload = messages.encode_detections(msg)
    assert messages.decode_detections(payload) == msg
    raw = json.loads(payload)
    assert raw["detections"][2]["range_m"] is None and raw["detections"][2]["range_source"] == "none"
    assert raw["stamp"] == {"mono_ns": 123_456_789, "wall_ns": 1_700_000_000_000_000_000}


def test_detections_decoder_names_the_bad_field() -> None:
    raw = json.loads(messages.encode_detections(_detections()))
    raw["detections"][1]["score"] = "high"
    with pytest.raises(MessageError, match=r"detections\.detections\[1\]\.score: expected a finite number"):
        messages.decode_detections(json.dumps(raw))
    del raw["detections"][1]["score"]
    with pytest.raises(MessageError, match=r"detections\[1\]\.score: missing"):
        messages.decode_detections(json.dumps(raw))
    raw = json.loads(messages.encode_detections(_detections()))
    raw["detections"][0]["range_source"] = "guess"
    with pytest.raises(MessageError, match="range_source: expected one of"):
        messages.decode_detections(json.dumps(raw))
    with pytest.raises(MessageError, match="not valid JSON"):
        messages.decode_detections(b"{not json")


def test_decoders_ignore_unknown_fields_for_forward_compatibility() -> None:
    raw = json.loads(messages.encode_detections(_detections()))
    raw["sea_state"] = {"beaufort": 3.0}
    raw["detections"][0]["track_id"] = 52
    assert messages.decode_detections(json.dumps(raw)) == _detections()


def test_vessel_pose_and_latitude_longitude_are_typed_and_optional() -> None:
    msg = _detections()
    msg.vessel_pose = VesselPose(lat_deg=52.0, lon_deg=4.0, heading_deg=80.0, autopilot_system=1)
    msg.detections[0].lat, msg.detections[0].lon = 52.0001, 4.0005
    assert messages.decode_detections(messages.encode_detections(msg)) == msg
    raw = json.loads(messages.encode_detections(_detections()))
    assert raw["vessel_pose"] is None and raw["detections"][0]["lat"] is None  # the encoder writes them null
    del raw["vessel_pose"]  # a producer older than these fields: read as None, not an error
    for detection in raw["detections"]:
        del detection["lat"], detection["lon"]
    assert messages.decode_detections(json.dumps(raw)) == _detections()
    raw["vessel_pose"] = {"lat_deg": "52 N"}
    with pytest.raises(MessageError, match=r"detections\.vessel_pose\.lat_deg: expected a finite number or null"):
        messages.decode_detections(json.dumps(raw))
    raw["vessel_pose"] = {"lat_deg": 52.0}
    with pytest.raises(MessageError, match=r"detections\.vessel_pose\.lon_deg: missing"):
        messages.decode_detections(json.dumps(raw))
    raw["vessel_pose"] = None
    raw["detections"][1]["lon"] = "east"
    with pytest.raises(MessageError, match=r"detections\.detections\[1\]\.lon: expected a finite number"):
        messages.decode_detections(json.dumps(raw))


def test_the_documented_detections_example_decodes() -> None:
    example = DOC.read_text().split("## `<prefix>/detections`", 1)[1].split("```json\n", 1)[1].split("```", 1)[0]
    msg = messages.decode_detections(example)
    assert msg.vessel_pose is not None and msg.vessel_pose.heading_deg == 80.0
    boat = msg.detections[0]
    place = body_to_latlon(PoseRecord(0, lat_deg=52.0, lon_deg=4.0, heading_deg=80.0), *boat.position_body_m)
    assert (boat.lat, boat.lon) == pytest.approx(place, abs=1e-7)  # the example's numbers are the real formula's
    assert msg.detections[2].lat is None and msg.detections[2].lon is None


def test_nan_is_refused_when_encoding() -> None:
    msg = _detections()
    msg.detections[0].range_m = float("nan")
    with pytest.raises(MessageError, match="NaN"):
        messages.encode_detections(msg)


def test_grid_round_trip_and_cell_lookup() -> None:
    grid = _grid()
    payload = messages.encode_grid(grid)
    assert len(payload) == GRID_HEADER.size + 200 * 200 and payload[:4] == b"USVG"
    back = messages.decode_grid(payload)
    assert (back.seq, back.stamp, back.cell_m, back.x_min, back.y_max) == (3, TimeStamp(5, 6), 0.5, 0.0, 50.0)
    np.testing.assert_array_equal(back.to_array(), grid.cells)
    # row 0 nearest, column 0 leftmost: x = 0.7 m is row 1, y = -49.9 m column 0
    assert back.cell_at(0.7, -49.9) == int(grid.cells[1, 0])
    assert back.cell_at(99.9, 49.9) == int(grid.cells[199, 199])
    assert back.cell_at(-0.1, 0.0) == UNKNOWN and back.cell_at(100.0, 0.0) == UNKNOWN
    assert sum(back.counts().values()) == 40_000


def test_truncated_grid_is_refused_with_the_byte_offset() -> None:
    payload = messages.encode_grid(_grid())
    with pytest.raises(MessageError, match=r"truncated at byte offset 1000: the header says 200x200 cells"):
        messages.decode_grid(payload[:1000])
    with pytest.raises(MessageError, match=rf"truncated at byte offset 20: the header needs {GRID_HEADER.size}"):
        messages.decode_grid(payload[:20])
    with pytest.raises(MessageError, match="not the magic"):
        messages.decode_grid(b"XXXX" + payload[4:])
    bad = bytearray(payload)
    bad[GRID_HEADER.size + 17] = 9
    with pytest.raises(MessageError, match=rf"byte offset {GRID_HEADER.size + 17} holds cell value 9"):
        messages.decode_grid(bytes(bad))
    with pytest.raises(MessageError, match="too long"):
        messages.decode_grid(payload + b"\x00")


def test_grid_refuses_cells_that_do_not_cover_the_extent() -> None:
    with pytest.raises(MessageError, match="need"):
        GridMsg(0, TimeStamp(0, 0), 0.5, 0.0, 100.0, -50.0, 50.0, np.zeros((10, 10), np.uint8))


def test_perception_record_round_trip_and_truncation() -> None:
    payload = messages.encode_perception(_detections(), _grid())
    frame = messages.decode_perception(payload)
    assert frame.detections == _detections()
    np.testing.assert_array_equal(frame.grid.cells, _grid().cells)
    detections_part, grid_part = messages.split_perception(payload)
    assert detections_part == messages.encode_detections(_detections())
    assert grid_part == messages.encode_grid(_grid())
    grid_start = 4 + len(detections_part) + 4
    with pytest.raises(MessageError, match=rf"truncated at byte offset {grid_start + 100}: the grid part of "
                                           rf"{len(grid_part)} bytes starts at byte {grid_start}"):
        messages.split_perception(payload[: grid_start + 100])
    with pytest.raises(MessageError, match="the detections length is missing"):
        messages.split_perception(payload[:2])


def test_status_and_info_round_trip() -> None:
    status = StatusMsg(
        seq=2, stamp=TimeStamp(1, 2), vessel="v1", health="degraded", degraded=["radar_lost"],
        components={
            "perception": ComponentStatus("degraded", "radar lost", 4242, 0.1, {"frames": 14.5},
                                          {"inference": {"p50": 30.0, "p99": 45.5}}, {"skipped_camera": 3}, 55.0, 180.2),
            "radar": ComponentStatus("failed", "no heartbeat for 3.0 s", None, None),
        },
        skipped={"perception.skipped_camera": 3}, lost={"publisher.dropped_perception": 1},
    )
    assert messages.decode_status(messages.encode_status(status)) == status
    raw = json.loads(messages.encode_status(status))
    raw["components"]["perception"]["counters"]["skipped_camera"] = 1.5
    with pytest.raises(MessageError, match=r"status\.components\.perception\.counters\.skipped_camera: expected an integer"):
        messages.decode_status(json.dumps(raw))
    info = InfoMsg("0.1.0", "v1", {"grid": {"cell_m": 0.5}}, {"model_name": "asy-vrnet-nano"})
    assert messages.decode_info(messages.encode_info(info)) == info


def test_every_topic_is_documented_with_its_key_rate_and_encoding() -> None:
    doc = DOC.read_text()
    for topic in topics.TOPICS:
        assert f"`<prefix>/{topic.suffix}`" in doc, topic.suffix
        if topic.encoding:
            assert topic.encoding in doc, topic.encoding
    assert topics.key("usv/v1/perception", "detections") == "usv/v1/perception/detections"
    assert topics.topic_of("usv/v1/perception/drivable_grid").decode is messages.decode_grid
    with pytest.raises(ValueError, match="not a concrete key expression"):
        topics.check_prefix("usv/*/perception")
    assert FREE == 1 and OCCUPIED == 2

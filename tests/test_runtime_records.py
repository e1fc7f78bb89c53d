"""Camera and radar records survive the byte encoding exactly, and a damaged payload is named by offset."""

from __future__ import annotations

import numpy as np
import pytest

from edge_runtime.interfaces.records import (
    CameraFrame,
    RadarFrame,
    RecordError,
    camera_record_bytes,
    decode_camera,
    decode_radar,
    encode_camera,
    encode_radar,
    radar_record_bytes,
)
from edge_runtime.runtime.stamps import Stamp
from edge_runtime.waterscenes.schema import Calibration, RadarPoints


def camera_frame(rng: np.random.Generator, calib: bool) -> CameraFrame:
    image = rng.integers(0, 256, (36, 64, 3), dtype=np.uint8)
    calibration = Calibration(rng.normal(size=(4, 4)), rng.normal(size=(3, 4))) if calib else None
    return CameraFrame(Stamp(7, 123_456_789, 1_700_000_000_000_000_000), image, "sim:scene 0 ✓", calibration)


@pytest.mark.parametrize("calib", [True, False])
def test_camera_round_trip(calib: bool) -> None:
    frame = camera_frame(np.random.default_rng(1), calib)
    payload = encode_camera(frame)
    assert len(payload) <= camera_record_bytes(64, 36)
    back = decode_camera(payload)
    assert back.stamp == frame.stamp and back.source == frame.source
    assert np.array_equal(back.image, frame.image) and back.image.shape == (36, 64, 3)
    if calib:
        assert np.array_equal(back.calib.T_camera_radar, frame.calib.T_camera_radar)
        assert np.array_equal(back.calib.P, frame.calib.P)
    else:
        assert back.calib is None


def test_radar_round_trip_keeps_extra_columns_and_nan() -> None:
    rng = np.random.default_rng(2)
    points = RadarPoints.from_columns(range=rng.uniform(1, 90, 50), x=rng.normal(size=50), host_speed=np.ones(50))
    frame = RadarFrame(Stamp(3, 5, 6), points, "replay:/data/radar/00001.csv")
    payload = encode_radar(frame)
    assert len(payload) <= radar_record_bytes(50)
    back = decode_radar(payload)
    assert back.stamp == frame.stamp and back.source == frame.source
    assert back.points.columns == points.columns and back.points.columns[-1] == "host_speed"
    assert np.array_equal(back.points.data, points.data, equal_nan=True)
    empty = decode_radar(encode_radar(RadarFrame(Stamp(0, 0, 0), RadarPoints.empty(), "x")))
    assert len(empty.points) == 0


def test_damaged_payloads_name_the_byte_offset() -> None:
    camera = encode_camera(camera_frame(np.random.default_rng(3), True))
    with pytest.raises(RecordError, match="byte offset 0: magic"):
        decode_camera(b"XXXX" + camera[4:])
    with pytest.raises(RecordError, match=r"byte offset \d+: 36x64x3 pixels need 6912 bytes, payload has 6911"):
        decode_camera(camera[:-1])
    with pytest.raises(RecordError, match="shorter than its"):
        decode_camera(camera[:10])
    with pytest.raises(RecordError, match="byte offset 4: version 9"):
        decode_camera(camera[:4] + bytes([9]) + camera[5:])
    radar = encode_radar(RadarFrame(Stamp(0, 0, 0), RadarPoints.from_columns(range=np.ones(4)), "r"))
    with pytest.raises(RecordError, match="radar record: byte offset"):
        decode_radar(radar + b"\x00")
    with pytest.raises(RecordError, match="magic"):
        decode_radar(camera)


def test_bad_frames_are_refused_before_encoding() -> None:
    with pytest.raises(ValueError, match="H x W x 3 uint8"):
        encode_camera(CameraFrame(Stamp(0, 0, 0), np.zeros((4, 4), np.uint8), "x"))

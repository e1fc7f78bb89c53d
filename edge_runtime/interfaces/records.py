"""The sensor records that cross processes (through ``LatestRing``) and their byte encodings.

Fixed little-endian headers followed by raw pixels or float64 rows: no pickle (a payload from
shared memory is data, never code) and no per-field parsing at frame rate. Decoders check every
length against the payload and raise ``RecordError`` naming the byte offset at fault.

Camera: ``USVC`` u8 version, u8 flags (1 = calibration follows), u32 height, u32 width,
i64 seq, i64 mono_ns, i64 wall_ns, u16 source length, source (UTF-8), [28 float64: T_camera_radar
4x4 then P 3x4], height*width*3 uint8 BGR.
Radar: ``USVR`` u8 version, u8 reserved, u32 rows, u16 columns, i64 seq, i64 mono_ns, i64 wall_ns,
u16 source length, source, per column u8 length + ASCII name, rows*columns float64.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from edge_runtime.runtime.stamps import Stamp
from edge_runtime.waterscenes.schema import Calibration, RadarPoints

VERSION = 1
CAMERA_HEADER = struct.Struct("<4sBBIIqqqH")
RADAR_HEADER = struct.Struct("<4sBBIHqqqH")
CALIB_VALUES = 28
HAS_CALIB = 1
MAX_SOURCE_BYTES = 1024
MAX_RADAR_COLUMNS = 64
MAX_COLUMN_NAME = 32


class RecordError(ValueError):
    """A payload that is not a well-formed record; the message names the byte offset."""


@dataclass
class CameraFrame:
    """One image as captured. ``calib`` travels with frames whose source knows it (sim, replay);
    None means "unchanged": perception keeps the last one it got, or the configured one."""

    stamp: Stamp
    image: np.ndarray  # H x W x 3 uint8 BGR; read-only when decoded from a payload
    source: str
    calib: Calibration | None = None


@dataclass
class RadarFrame:
    """One radar frame: WaterScenes columns in the radar's own frame (X right, Y down, Z forward)."""

    stamp: Stamp
    points: RadarPoints
    source: str


def camera_record_bytes(width: int, height: int) -> int:
    """The largest encoded size of a camera frame of that size (a ring's slot size)."""
    return CAMERA_HEADER.size + MAX_SOURCE_BYTES + CALIB_VALUES * 8 + width * height * 3


def radar_record_bytes(max_points: int, columns: int = MAX_RADAR_COLUMNS) -> int:
    """The largest encoded size of a radar frame of up to ``max_points`` rows of ``columns``."""
    return RADAR_HEADER.size + MAX_SOURCE_BYTES + columns * (1 + MAX_COLUMN_NAME) + max_points * columns * 8


def _source_bytes(source: str) -> bytes:
    data = source.encode("utf-8")
    if len(data) > MAX_SOURCE_BYTES:
        raise ValueError(f"source name of {len(data)} bytes is longer than {MAX_SOURCE_BYTES}: {source[:60]!r}...")
    return data


def encode_camera(frame: CameraFrame) -> bytes:
    image = frame.image
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"camera image must be H x W x 3 uint8, got {image.shape} {image.dtype}")
    source = _source_bytes(frame.source)
    calib = b""
    if frame.calib is not None:
        calib = np.concatenate([frame.calib.T_camera_radar.ravel(), frame.calib.P.ravel()]).astype("<f8").tobytes()
    header = CAMERA_HEADER.pack(b"USVC", VERSION, HAS_CALIB if calib else 0, image.shape[0], image.shape[1],
                                frame.stamp.seq, frame.stamp.mono_ns, frame.stamp.wall_ns, len(source))
    return b"".join((header, source, calib, np.ascontiguousarray(image).data))


def _header(payload: bytes, layout: struct.Struct, magic: bytes, what: str) -> tuple:
    if len(payload) < layout.size:
        raise RecordError(f"{what} record: {len(payload)} bytes, shorter than its {layout.size}-byte header")
    fields = layout.unpack_from(payload, 0)
    if fields[0] != magic:
        raise RecordError(f"{what} record: byte offset 0: magic {fields[0]!r}, expected {magic!r}")
    if fields[1] != VERSION:
        raise RecordError(f"{what} record: byte offset 4: version {fields[1]}, this runtime reads {VERSION}")
    return fields


def _expect(payload: bytes, end: int, offset: int, what: str, part: str) -> None:
    if len(payload) < end:
        raise RecordError(f"{what} record: byte offset {offset}: {part} needs {end - offset} bytes, "
                          f"only {len(payload) - offset} left")


def _source(payload: bytes, offset: int, length: int, what: str) -> str:
    _expect(payload, offset + length, offset, what, "source name")
    try:
        return payload[offset : offset + length].decode("utf-8")
    except UnicodeDecodeError as error:
        raise RecordError(f"{what} record: byte offset {offset + error.start}: source name is not UTF-8") from None


def decode_camera(payload: bytes) -> CameraFrame:
    _, _, flags, height, width, seq, mono_ns, wall_ns, source_len = _header(payload, CAMERA_HEADER, b"USVC", "camera")
    offset = CAMERA_HEADER.size
    source = _source(payload, offset, source_len, "camera")
    offset += source_len
    calib = None
    if flags & HAS_CALIB:
        _expect(payload, offset + CALIB_VALUES * 8, offset, "camera", "calibration")
        values = np.frombuffer(payload, "<f8", CALIB_VALUES, offset)
        calib = Calibration(values[:16].reshape(4, 4), values[16:].reshape(3, 4))
        offset += CALIB_VALUES * 8
    size = height * width * 3
    if len(payload) != offset + size:
        raise RecordError(f"camera record: byte offset {offset}: {height}x{width}x3 pixels need {size} bytes, "
                          f"payload has {len(payload) - offset}")
    image = np.frombuffer(payload, np.uint8, size, offset).reshape(height, width, 3)
    return CameraFrame(Stamp(seq, mono_ns, wall_ns), image, source, calib)


def encode_radar(frame: RadarFrame) -> bytes:
    points = frame.points
    if len(points.columns) > MAX_RADAR_COLUMNS:
        raise ValueError(f"radar frame has {len(points.columns)} columns, at most {MAX_RADAR_COLUMNS} are carried")
    if any(len(c) > MAX_COLUMN_NAME for c in points.columns):
        raise ValueError(f"radar column names are limited to {MAX_COLUMN_NAME} characters: {points.columns}")
    source = _source_bytes(frame.source)
    names = b"".join(bytes([len(n)]) + n for n in (c.encode("ascii") for c in points.columns))
    header = RADAR_HEADER.pack(b"USVR", VERSION, 0, len(points), len(points.columns),
                               frame.stamp.seq, frame.stamp.mono_ns, frame.stamp.wall_ns, len(source))
    return b"".join((header, source, names, np.ascontiguousarray(points.data, "<f8").data))


def decode_radar(payload: bytes) -> RadarFrame:
    _, _, _, rows, ncols, seq, mono_ns, wall_ns, source_len = _header(payload, RADAR_HEADER, b"USVR", "radar")
    offset = RADAR_HEADER.size
    source = _source(payload, offset, source_len, "radar")
    offset += source_len
    columns = []
    for _ in range(ncols):
        _expect(payload, offset + 1, offset, "radar", "column name length")
        length = payload[offset]
        _expect(payload, offset + 1 + length, offset, "radar", "column name")
        try:
            columns.append(payload[offset + 1 : offset + 1 + length].decode("ascii"))
        except UnicodeDecodeError:
            raise RecordError(f"radar record: byte offset {offset + 1}: column name is not ASCII") from None
        offset += 1 + length
    size = rows * ncols * 8
    if len(payload) != offset + size:
        raise RecordError(f"radar record: byte offset {offset}: {rows} rows x {ncols} columns need {size} bytes, "
                          f"payload has {len(payload) - offset}")
    data = np.frombuffer(payload, "<f8", rows * ncols, offset).reshape(rows, ncols)
    try:
        points = RadarPoints(data, tuple(columns))
    except ValueError as error:
        raise RecordError(f"radar record: byte offset {RADAR_HEADER.size + source_len}: {error}") from None
    return RadarFrame(Stamp(seq, mono_ns, wall_ns), points, source)

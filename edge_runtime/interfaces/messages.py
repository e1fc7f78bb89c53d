"""Every message the runtime emits, with its encoder and a strict, typed decoder.

The same messages travel in the ``perception`` shared-memory ring (read by the MAVLink bridge) and
on zenoh (read by dashboards; the publisher adds the vessel's pose and the detections' latitude and
longitude on the way out), so a dashboard needs nothing but ``pip install usv-edge`` and
``decode_detections`` / ``decode_grid`` / ``decode_status`` / ``decode_info``
(docs/interfaces.md has every field with examples).

Decoders never guess: a missing field, a value of the wrong type or a truncated binary message is
a ``MessageError`` naming the message and the field (JSON) or the byte offset (binary), because a
defaulted range or a misread grid cell would tell the boat water is clear when it is not. Unknown
JSON fields are ignored, so newer producers may add fields without breaking older readers, and
fields added later (``vessel_pose``, a detection's ``lat``/``lon``) may be absent, read as None.

Conventions: times are nanoseconds of the capture (``mono_ns`` of the producer's monotonic clock,
for latency and staleness on the same machine; ``wall_ns`` of its UTC clock, to line streams up
across machines). Body frame: x forward, y right (metres, origin on the water below the camera);
bearings in degrees, 0 = forward, positive clockwise (right).
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np


class MessageError(ValueError):
    """A message that cannot be decoded or encoded; says which message and which field or byte."""


# --------------------------------------------------------------------------- shared pieces


@dataclass(frozen=True)
class TimeStamp:
    """Capture time of the data a message describes."""

    mono_ns: int
    wall_ns: int


class _Fields:
    """Typed access to one JSON object; every error names the message and the dotted field.

    Every field must be present; "optional" ones may be null (the encoders always write them).
    Fields added after a message's first version may also be absent (``present``)."""

    def __init__(self, data: Any, where: str) -> None:
        if not isinstance(data, dict):
            raise MessageError(f"{where}: expected a JSON object, got {type(data).__name__}")
        self.data, self.where = data, where

    def present(self, name: str) -> bool:
        """Whether a field that older producers do not write is here and not null."""
        return self.data.get(name) is not None

    def _get(self, name: str) -> Any:
        if name not in self.data:
            raise MessageError(f"{self.where}.{name}: missing")
        return self.data[name]

    def _fail(self, name: str, expected: str, value: Any) -> MessageError:
        return MessageError(f"{self.where}.{name}: expected {expected}, got {value!r}")

    def integer(self, name: str, optional: bool = False) -> int | None:
        value = self._get(name)
        if value is None and optional:
            return None
        if not _is_int(value):
            raise self._fail(name, "an integer" + (" or null" if optional else ""), value)
        return value

    def number(self, name: str, optional: bool = False) -> float | None:
        value = self._get(name)
        if value is None and optional:
            return None
        if not _is_number(value):
            raise self._fail(name, "a finite number" + (" or null" if optional else ""), value)
        return float(value)

    def text(self, name: str, choices: tuple[str, ...] | None = None) -> str:
        value = self._get(name)
        if not isinstance(value, str) or (choices is not None and value not in choices):
            raise self._fail(name, f"one of {list(choices)}" if choices else "a string", value)
        return value

    def numbers(self, name: str, length: int, optional: bool = False) -> tuple[float, ...] | None:
        value = self._get(name)
        if value is None and optional:
            return None
        if not (isinstance(value, list) and len(value) == length and all(_is_number(v) for v in value)):
            raise self._fail(name, f"a list of {length} finite numbers" + (" or null" if optional else ""), value)
        return tuple(float(v) for v in value)

    def integers(self, name: str) -> list[int]:
        value = self._get(name)
        if not (isinstance(value, list) and all(_is_int(v) for v in value)):
            raise self._fail(name, "a list of integers", value)
        return list(value)

    def texts(self, name: str) -> list[str]:
        value = self._get(name)
        if not (isinstance(value, list) and all(isinstance(v, str) for v in value)):
            raise self._fail(name, "a list of strings", value)
        return list(value)

    def number_map(self, name: str, integers: bool = False) -> dict[str, Any]:
        value = self._get(name)
        if not isinstance(value, dict):
            raise self._fail(name, "an object of numbers", value)
        for key, item in value.items():
            if not (_is_int(item) if integers else _is_number(item)):
                expected = "an integer" if integers else "a finite number"
                raise MessageError(f"{self.where}.{name}.{key}: expected {expected}, got {item!r}")
        return {key: (int(item) if integers else float(item)) for key, item in value.items()}

    def obj(self, name: str) -> "_Fields":
        return _Fields(self._get(name), f"{self.where}.{name}")

    def items(self, name: str) -> list["_Fields"]:
        value = self._get(name)
        if not isinstance(value, list):
            raise self._fail(name, "a list", value)
        return [_Fields(item, f"{self.where}.{name}[{i}]") for i, item in enumerate(value)]

    def stamp(self) -> TimeStamp:
        stamp = self.obj("stamp")
        return TimeStamp(stamp.integer("mono_ns"), stamp.integer("wall_ns"))


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _dump(message: str, value: dict[str, Any]) -> bytes:
    try:
        return json.dumps(value, allow_nan=False, separators=(",", ":")).encode()
    except ValueError as error:  # NaN or inf: a producer bug, never sent as an invalid number
        raise MessageError(f"{message}: cannot encode a NaN or infinite value ({error}); use null for 'unknown'") from None


def _load(message: str, payload: bytes | bytearray | memoryview | str) -> _Fields:
    try:
        return _Fields(json.loads(bytes(payload) if not isinstance(payload, str) else payload), message)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise MessageError(f"{message}: not valid JSON ({error})") from None


# --------------------------------------------------------------------------- detections

RANGE_SOURCES = ("radar", "water_plane", "none")


@dataclass
class Detection:
    """One detected object: its box, and where it is as radar or the water plane place it.

    ``range_m`` is the horizontal distance from the body origin and ``bearing_deg`` the direction
    of ``position_body_m``; ``radial_velocity_mps`` is the radar's range rate relative to the vessel
    (positive = moving away) and ``elevation_deg`` the radar's elevation of the return cluster
    (positive up). All four and the position are null when ``range_source`` is "none"; velocity and
    elevation are null unless the source is "radar"."""

    class_id: int
    class_name: str
    score: float
    box_xyxy: tuple[float, float, float, float]  # original image pixels
    range_m: float | None = None
    bearing_deg: float | None = None
    radial_velocity_mps: float | None = None
    elevation_deg: float | None = None
    position_body_m: tuple[float, float] | None = None  # (x forward, y right)
    range_source: str = "none"
    radar_points: int = 0  # radar returns in the cluster that gave the range (0 unless "radar")
    lat: float | None = None  # WGS-84 degrees of position_body_m, placed by the vessel's pose (publisher)
    lon: float | None = None

    def __post_init__(self) -> None:
        if self.range_source not in RANGE_SOURCES:
            raise MessageError(f"detection.range_source: expected one of {list(RANGE_SOURCES)}, got {self.range_source!r}")


@dataclass(frozen=True, kw_only=True)
class VesselPose:
    """Where the autopilot says the vessel is (HEARTBEAT, ATTITUDE, GLOBAL_POSITION_INT through the
    MAVLink bridge); a value is None until the autopilot has sent it. Keyword-only, so the bridge's
    ring record (``interfaces.pose.PoseRecord``) can add its arrival time in front."""

    lat_deg: float | None = None  # WGS-84
    lon_deg: float | None = None
    alt_m: float | None = None  # above mean sea level
    heading_deg: float | None = None  # clockwise from true north
    roll_deg: float | None = None
    pitch_deg: float | None = None
    ground_speed_mps: float | None = None
    autopilot_system: int | None = None  # MAVLink system id of the autopilot heard


@dataclass
class DetectionsMsg:
    """Every detection of one processed camera frame (or, with the camera lost, of one radar tick)."""

    seq: int  # this message's sequence number; gaps mean messages the reader missed
    stamp: TimeStamp  # capture time of the camera frame (of the newest radar frame without camera)
    camera_seq: int  # -1 when the camera is lost
    radar_seqs: list[int]  # radar frames fused, oldest first; empty when the radar is lost
    latency_ms: dict[str, float]  # per stage, and "total" = capture to message
    degraded: list[str]  # e.g. ["radar_lost"]; empty when every input is healthy
    detections: list[Detection] = field(default_factory=list)
    vessel_pose: VesselPose | None = None  # the autopilot's, added by the publisher; None without a fresh one


def encode_detections(msg: DetectionsMsg) -> bytes:
    return _dump("detections", asdict(msg))


def decode_detections(payload: bytes | bytearray | memoryview | str) -> DetectionsMsg:
    top = _load("detections", payload)
    detections = []
    for item in top.items("detections"):
        detections.append(Detection(
            class_id=item.integer("class_id"), class_name=item.text("class_name"), score=item.number("score"),
            box_xyxy=item.numbers("box_xyxy", 4), range_m=item.number("range_m", True),
            bearing_deg=item.number("bearing_deg", True),
            radial_velocity_mps=item.number("radial_velocity_mps", True),
            elevation_deg=item.number("elevation_deg", True),
            position_body_m=item.numbers("position_body_m", 2, optional=True),
            range_source=item.text("range_source", RANGE_SOURCES), radar_points=item.integer("radar_points"),
            lat=item.number("lat") if item.present("lat") else None,
            lon=item.number("lon") if item.present("lon") else None,
        ))
    return DetectionsMsg(
        seq=top.integer("seq"), stamp=top.stamp(), camera_seq=top.integer("camera_seq"),
        radar_seqs=top.integers("radar_seqs"), latency_ms=top.number_map("latency_ms"),
        degraded=top.texts("degraded"), detections=detections,
        vessel_pose=_decode_pose(top.obj("vessel_pose")) if top.present("vessel_pose") else None,
    )


def _decode_pose(pose: _Fields) -> VesselPose:
    return VesselPose(
        lat_deg=pose.number("lat_deg", True), lon_deg=pose.number("lon_deg", True), alt_m=pose.number("alt_m", True),
        heading_deg=pose.number("heading_deg", True), roll_deg=pose.number("roll_deg", True),
        pitch_deg=pose.number("pitch_deg", True), ground_speed_mps=pose.number("ground_speed_mps", True),
        autopilot_system=pose.integer("autopilot_system", True),
    )


# --------------------------------------------------------------------------- drivable grid

GRID_MAGIC = b"USVG"
GRID_VERSION = 1
# magic, version, seq, mono_ns, wall_ns, cell_m, x_min, x_max, y_min, y_max, rows, cols
GRID_HEADER = struct.Struct("<4sBQQQfffffHH")
UNKNOWN, FREE, OCCUPIED = 0, 1, 2
CELL_NAMES = ("unknown", "free", "occupied")


@dataclass
class GridMsg:
    """The drivable-area grid on the water plane, body frame.

    ``cells[r, c]`` covers x in [x_min + r * cell_m, x_min + (r + 1) * cell_m) and y in
    [y_min + c * cell_m, ...): row 0 is the nearest strip, column 0 the leftmost. Values are
    UNKNOWN (0, not seen), FREE (1, water) or OCCUPIED (2: not water, a detection, or a radar
    return above the water)."""

    seq: int
    stamp: TimeStamp
    cell_m: float
    x_min: float
    x_max: float
    y_min: float
    y_max: float
    cells: np.ndarray  # (rows, cols) uint8

    def __post_init__(self) -> None:
        cells = np.asarray(self.cells)
        if cells.ndim != 2 or cells.dtype != np.uint8:
            raise MessageError(f"grid.cells: expected a 2-D uint8 array, got {cells.dtype} of shape {cells.shape}")
        if cells.shape[0] > 0xFFFF or cells.shape[1] > 0xFFFF:
            raise MessageError(f"grid.cells: {cells.shape} exceeds 65535 rows or columns")
        if not (self.cell_m > 0 and self.x_max > self.x_min and self.y_max > self.y_min):
            raise MessageError(
                f"grid: needs cell_m > 0, x_min < x_max and y_min < y_max, got cell_m={self.cell_m}, "
                f"x {self.x_min}..{self.x_max}, y {self.y_min}..{self.y_max}"
            )
        expected = (round((self.x_max - self.x_min) / self.cell_m), round((self.y_max - self.y_min) / self.cell_m))
        if cells.shape != expected:
            raise MessageError(
                f"grid: {cells.shape[0]}x{cells.shape[1]} cells do not cover x {self.x_min}..{self.x_max}, "
                f"y {self.y_min}..{self.y_max} at {self.cell_m} m (that needs {expected[0]}x{expected[1]})"
            )
        self.cells = cells

    @property
    def rows(self) -> int:
        return int(self.cells.shape[0])

    @property
    def cols(self) -> int:
        return int(self.cells.shape[1])

    def cell_at(self, x: float, y: float) -> int:
        """The value of the cell holding body point (x, y); UNKNOWN outside the grid (never seen)."""
        row = math.floor((x - self.x_min) / self.cell_m)
        col = math.floor((y - self.y_min) / self.cell_m)
        if 0 <= row < self.rows and 0 <= col < self.cols:
            return int(self.cells[row, col])
        return UNKNOWN

    def to_array(self) -> np.ndarray:
        """(rows, cols) uint8; row 0 nearest, column 0 leftmost."""
        return self.cells

    def counts(self) -> dict[str, int]:
        """How many cells are unknown / free / occupied."""
        counts = np.bincount(self.cells.ravel(), minlength=3)
        return {name: int(counts[i]) for i, name in enumerate(CELL_NAMES)}


def encode_grid(msg: GridMsg) -> bytes:
    header = GRID_HEADER.pack(GRID_MAGIC, GRID_VERSION, msg.seq, msg.stamp.mono_ns, msg.stamp.wall_ns, msg.cell_m,
                              msg.x_min, msg.x_max, msg.y_min, msg.y_max, msg.rows, msg.cols)
    return header + np.ascontiguousarray(msg.cells).tobytes()


def decode_grid(payload: bytes | bytearray | memoryview) -> GridMsg:
    data = memoryview(payload).cast("B")
    if len(data) < GRID_HEADER.size:
        raise MessageError(
            f"grid: truncated at byte offset {len(data)}: the header needs {GRID_HEADER.size} bytes"
        )
    magic, version, seq, mono, wall, cell_m, x_min, x_max, y_min, y_max, rows, cols = GRID_HEADER.unpack_from(data)
    if magic != GRID_MAGIC:
        raise MessageError(f"grid: bytes 0..3 are {bytes(magic)!r}, not the magic {GRID_MAGIC!r}: not a grid message")
    if version != GRID_VERSION:
        raise MessageError(f"grid: byte offset 4 holds version {version}; this usv-edge reads version {GRID_VERSION}")
    end = GRID_HEADER.size + rows * cols
    if len(data) != end:
        state = "truncated" if len(data) < end else "too long"
        raise MessageError(
            f"grid: {state} at byte offset {min(len(data), end)}: the header says {rows}x{cols} cells, "
            f"which end at byte {end}, but the message has {len(data)} bytes"
        )
    cells = np.frombuffer(data, np.uint8, rows * cols, GRID_HEADER.size).reshape(rows, cols).copy()
    bad = np.flatnonzero(cells.ravel() > OCCUPIED)
    if bad.size:
        raise MessageError(
            f"grid: byte offset {GRID_HEADER.size + int(bad[0])} holds cell value {int(cells.ravel()[bad[0]])}; "
            f"cells are 0 unknown, 1 free, 2 occupied"
        )
    return GridMsg(seq, TimeStamp(mono, wall), cell_m, x_min, x_max, y_min, y_max, cells)


# --------------------------------------------------------------------------- the perception ring record

_PART_LENGTH = struct.Struct("<I")
MAX_DETECTIONS_BYTES = 256 * 1024  # room for the detections JSON in a perception record


def perception_record_bytes(rows: int, cols: int) -> int:
    """The largest perception record with a grid of that size (the perception ring's slot size)."""
    return 2 * _PART_LENGTH.size + MAX_DETECTIONS_BYTES + GRID_HEADER.size + rows * cols


@dataclass
class PerceptionFrame:
    """One record of the ``perception`` ring: what the perception process made of one frame."""

    detections: DetectionsMsg
    grid: GridMsg


def encode_perception(detections: DetectionsMsg, grid: GridMsg) -> bytes:
    """Two parts, each a little-endian u32 length then the part: detections JSON, grid binary."""
    parts = (encode_detections(detections), encode_grid(grid))
    return b"".join(_PART_LENGTH.pack(len(p)) + p for p in parts)


def split_perception(payload: bytes | bytearray | memoryview) -> tuple[bytes, bytes]:
    """The two encoded parts (detections JSON, grid binary), as they go on zenoh unchanged."""
    data = memoryview(payload).cast("B")
    parts, offset = [], 0
    for name in ("detections", "grid"):
        if offset + _PART_LENGTH.size > len(data):
            raise MessageError(f"perception record: truncated at byte offset {len(data)}: the {name} length is missing")
        (length,) = _PART_LENGTH.unpack_from(data, offset)
        offset += _PART_LENGTH.size
        if offset + length > len(data):
            raise MessageError(
                f"perception record: truncated at byte offset {len(data)}: the {name} part of {length} bytes "
                f"starts at byte {offset}"
            )
        parts.append(bytes(data[offset : offset + length]))
        offset += length
    if offset != len(data):
        raise MessageError(f"perception record: {len(data) - offset} unexpected bytes after byte offset {offset}")
    return parts[0], parts[1]


def decode_perception(payload: bytes | bytearray | memoryview) -> PerceptionFrame:
    detections, grid = split_perception(payload)
    return PerceptionFrame(decode_detections(detections), decode_grid(grid))


# --------------------------------------------------------------------------- status

HEALTH_STATES = ("ok", "degraded", "failed")
COMPONENT_STATES = ("starting", "ok", "degraded", "failed")


@dataclass
class ComponentStatus:
    """One process as its health record last described it."""

    state: str  # starting | ok | degraded | failed
    reason: str
    pid: int | None
    alive_age_s: float | None  # seconds since its last heartbeat; null if it never beat
    rates_hz: dict[str, float] = field(default_factory=dict)
    latency_ms: dict[str, dict[str, float]] = field(default_factory=dict)  # stage -> {"p50", "p99"}
    counters: dict[str, int] = field(default_factory=dict)
    cpu_percent: float | None = None
    rss_mb: float | None = None


@dataclass
class StatusMsg:
    """The runtime's health at 1 Hz: overall, the reasons it is degraded, and every component."""

    seq: int
    stamp: TimeStamp  # when the status was taken
    vessel: str
    health: str  # ok | degraded | failed
    degraded: list[str]  # why health is not "ok" (e.g. "radar_lost", "camera: reconnecting")
    components: dict[str, ComponentStatus]
    # "<component>.<counter>" -> frames, non-zero only (``frame_gaps``): skipped by design, and lost
    skipped: dict[str, int] = field(default_factory=dict)
    lost: dict[str, int] = field(default_factory=dict)
    # The model perception loaded and why: precision, file, requested, cpu, reason ({} until it has one)
    model: dict[str, str] = field(default_factory=dict)


def frame_gaps(counters: Mapping[str, Mapping[str, int]]) -> tuple[dict[str, int], dict[str, int]]:
    """The frames each component skipped by design (counters named ``skipped*``: perception takes
    the newest camera frame, not every one) and those lost (``dropped*``: a reader missed records
    it should have seen, a frame no one took), from component -> counters, as
    ``"<component>.<counter>"`` -> count, non-zero only."""
    def named(prefix: str) -> dict[str, int]:
        return {f"{component}.{name}": count for component, values in counters.items()
                for name, count in values.items() if name.startswith(prefix) and count}

    return named("skipped"), named("dropped")


def encode_status(msg: StatusMsg) -> bytes:
    return _dump("status", asdict(msg))


def decode_status(payload: bytes | bytearray | memoryview | str) -> StatusMsg:
    top = _load("status", payload)
    components = {}
    listed = top.obj("components")
    for name in listed.data:
        item = listed.obj(name)
        latency = item.obj("latency_ms")
        components[name] = ComponentStatus(
            state=item.text("state", COMPONENT_STATES), reason=item.text("reason"), pid=item.integer("pid", True),
            alive_age_s=item.number("alive_age_s", True), rates_hz=item.number_map("rates_hz"),
            latency_ms={stage: latency.number_map(stage) for stage in latency.data},
            counters=item.number_map("counters", integers=True), cpu_percent=item.number("cpu_percent", True),
            rss_mb=item.number("rss_mb", True),
        )
    return StatusMsg(
        seq=top.integer("seq"), stamp=top.stamp(), vessel=top.text("vessel"),
        health=top.text("health", HEALTH_STATES), degraded=top.texts("degraded"), components=components,
        skipped=top.number_map("skipped", integers=True), lost=top.number_map("lost", integers=True),
        model={key: top.obj("model").text(key) for key in top.data["model"]} if top.present("model") else {},
    )


# --------------------------------------------------------------------------- runtime info (the queryable)


@dataclass
class InfoMsg:
    """The reply of the ``info`` queryable: what is running, configured how, with which model."""

    version: str  # usv-edge version
    vessel: str
    config: dict[str, Any]  # the running configuration, section -> field -> value
    model: dict[str, Any]  # the model's metadata (model_metadata.ModelMetadata fields)


def encode_info(msg: InfoMsg) -> bytes:
    return _dump("info", asdict(msg))


def decode_info(payload: bytes | bytearray | memoryview | str) -> InfoMsg:
    top = _load("info", payload)
    return InfoMsg(version=top.text("version"), vessel=top.text("vessel"), config=top.obj("config").data,
                   model=top.obj("model").data)


def plain(value: Any) -> Any:
    """Dataclasses, tuples, paths and numpy scalars to JSON-ready values (for InfoMsg)."""
    if hasattr(value, "__dataclass_fields__"):
        return {k: plain(v) for k, v in vars(value).items() if not k.startswith("_")}
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)

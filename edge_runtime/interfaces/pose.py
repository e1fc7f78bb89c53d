"""The vessel's pose from the autopilot, and the obstacles' latitude and longitude from it.

The MAVLink bridge reads HEARTBEAT, ATTITUDE and GLOBAL_POSITION_INT and keeps the newest pose in
the ``vessel`` stream (a ``PoseRecord``, JSON); the publisher keeps one ``VesselPoseReader`` on it
and adds the pose to the published detections with ``georeference_detections``: a ``vessel_pose``
object and, per detection with a body position, ``lat`` / ``lon`` (``messages.decode_detections``
reads them; older decoders ignore them). A pose older than ``POSE_MAX_AGE_S`` is left out rather
than placing obstacles where the vessel was.

Body frame: x forward, y right. Heading: degrees clockwise from true north. Positions use a local
flat-earth step from the vessel (metres to degrees on the WGS-84 equator radius), accurate to well
under a metre over the grid's 100 m.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass, fields

from edge_runtime.interfaces.messages import MessageError, VesselPose, _decode_pose, _load
from edge_runtime.runtime import streams

EARTH_RADIUS_M = 6378137.0
POSE_MAX_AGE_S = 2.0
ATTACH_RETRY_S = 1.0  # how often a reader looks for the vessel ring before the bridge created it
PUBLISHED_FIELDS = tuple(f.name for f in fields(VesselPose))

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PoseRecord(VesselPose):
    """The bridge's record in the vessel ring: the pose, and when its newest value arrived."""

    mono_ns: int  # our monotonic time when the newest of these values arrived

    def to_json(self) -> bytes:
        return json.dumps(asdict(self), separators=(",", ":")).encode()

    @classmethod
    def from_json(cls, payload: bytes) -> "PoseRecord":
        """Strict, as the zenoh decoders: a missing or mistyped field is a ``MessageError`` naming it."""
        record = _load("pose record", payload)
        return cls(mono_ns=record.integer("mono_ns"), **asdict(_decode_pose(record)))


def body_to_latlon(pose: VesselPose, x_m: float, y_m: float) -> tuple[float, float] | None:
    """Latitude and longitude of body point (x forward, y right); None without position or heading."""
    if pose.lat_deg is None or pose.lon_deg is None or pose.heading_deg is None:
        return None
    heading = math.radians(pose.heading_deg)
    north = x_m * math.cos(heading) - y_m * math.sin(heading)
    east = x_m * math.sin(heading) + y_m * math.cos(heading)
    lat = pose.lat_deg + math.degrees(north / EARTH_RADIUS_M)
    lon = pose.lon_deg + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(pose.lat_deg))))
    return lat, lon


def georeference_detections(detections_json: bytes, pose: PoseRecord | None, now_ns: int) -> bytes:
    """The detections message with ``vessel_pose`` (null without a fresh pose) and per-detection
    ``lat``/``lon`` (null where unknown) added; everything else unchanged."""
    message = json.loads(detections_json)
    fresh = pose is not None and now_ns - pose.mono_ns <= POSE_MAX_AGE_S * 1e9
    message["vessel_pose"] = {name: getattr(pose, name) for name in PUBLISHED_FIELDS} if fresh else None
    for detection in message.get("detections", []):
        position = detection.get("position_body_m")
        place = body_to_latlon(pose, *position) if fresh and position is not None else None
        detection["lat"], detection["lon"] = place if place is not None else (None, None)
    return json.dumps(message, separators=(",", ":")).encode()


class VesselPoseReader:
    """One long-lived reader of the vessel ring: attaches when the ring appears (the bridge may start
    after the reader, or be disabled), then keeps it open and decodes a record only when it is new."""

    def __init__(self, instance: str) -> None:
        self._reader = streams.reader(streams.VESSEL, instance, ATTACH_RETRY_S)
        self._seq = -1
        self._pose: PoseRecord | None = None

    def latest(self) -> PoseRecord | None:
        """The newest pose the bridge wrote (None: no bridge, no autopilot heard yet, or unreadable)."""
        ring = self._reader.ring()
        record = ring.latest(self._seq) if ring is not None else None
        if record is not None:
            self._seq = record.stamp.seq
            try:
                self._pose = PoseRecord.from_json(record.payload)
            except MessageError as error:
                self._pose = None
                log.warning("vessel pose record %d ignored: %s", record.stamp.seq, error)
        return self._pose

    def close(self) -> None:
        self._reader.close()

    def __enter__(self) -> "VesselPoseReader":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

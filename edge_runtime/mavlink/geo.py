"""The vessel's pose from the autopilot, and the obstacles' latitude and longitude from it.

The bridge reads HEARTBEAT, ATTITUDE and GLOBAL_POSITION_INT and keeps the newest pose in the
``vessel`` ring (JSON); the publisher adds it to the published detections with
``georeference_detections``: a ``vessel_pose`` object and, per detection with a body position,
``lat`` / ``lon``. Decoders ignore fields they do not know, so older dashboards keep working.
A pose older than ``POSE_MAX_AGE_S`` is left out rather than placing obstacles where the vessel was.

Body frame: x forward, y right. Heading: degrees clockwise from true north. Positions use a local
flat-earth step from the vessel (metres to degrees on the WGS-84 equator radius), accurate to well
under a metre over the grid's 100 m.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass

from edge_runtime.runtime.shm import LatestRing, ring_name

EARTH_RADIUS_M = 6378137.0
POSE_MAX_AGE_S = 2.0
VESSEL_STREAM = "vessel"
VESSEL_SLOT_BYTES = 4096


@dataclass(frozen=True)
class VesselPose:
    """Where the autopilot says the vessel is (fields None until the autopilot has sent them)."""

    mono_ns: int  # our monotonic time when the newest of these values arrived
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_m: float | None = None  # above mean sea level
    heading_deg: float | None = None  # clockwise from true north
    roll_deg: float | None = None
    pitch_deg: float | None = None
    ground_speed_mps: float | None = None
    autopilot_system: int | None = None  # system id of the autopilot heard

    def to_json(self) -> bytes:
        return json.dumps(asdict(self), separators=(",", ":")).encode()

    @classmethod
    def from_json(cls, payload: bytes) -> "VesselPose":
        return cls(**json.loads(payload))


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


def georeference_detections(detections_json: bytes, pose: VesselPose | None, now_ns: int) -> bytes:
    """The detections message with ``vessel_pose`` (null without a fresh pose) and per-detection
    ``lat``/``lon`` (null where unknown) added; everything else unchanged."""
    message = json.loads(detections_json)
    fresh = pose is not None and now_ns - pose.mono_ns <= POSE_MAX_AGE_S * 1e9
    message["vessel_pose"] = {k: v for k, v in asdict(pose).items() if k != "mono_ns"} if fresh else None
    for detection in message.get("detections", []):
        position = detection.get("position_body_m")
        place = body_to_latlon(pose, *position) if fresh and position is not None else None
        detection["lat"], detection["lon"] = place if place is not None else (None, None)
    return json.dumps(message, separators=(",", ":")).encode()


def read_vessel_pose(instance: str) -> VesselPose | None:
    """The newest pose the bridge wrote (None: no bridge, no autopilot heard yet, or unreadable)."""
    try:
        with LatestRing(ring_name(instance, VESSEL_STREAM)) as ring:
            record = ring.latest()
    except (FileNotFoundError, ValueError):
        return None
    if record is None:
        return None
    try:
        return VesselPose.from_json(record.payload)
    except (ValueError, TypeError):
        return None

"""The obstacle feed: the newest perception frame in, OBSTACLE_DISTANCE, HEARTBEAT and STATUSTEXT out.

Per frame, a hard bound: a frame older than ``stale_ms`` (from its capture) is never sent. Sends run
at ``[mavlink] rate_hz``: OBSTACLE_DISTANCE (sensor radar, frame BODY_FRD, sectors from
``sectors.py``, ``time_usec`` = the capture time on the autopilot's clock once TIMESYNC answers, on
the UTC clock until then) and optionally one OBSTACLE_DISTANCE_3D per ranged detection.

What is *reported* (HEARTBEAT ``system_status``, one STATUSTEXT per change, the log line, the
bridge's health) changes with hysteresis, so perception whose latency hovers near ``stale_ms`` shows
as one steady "stale", not a flicker: a worse state (degraded, stale) is reported the moment it
happens; a better one only after it held without a single relapse for 2 s, 4 s after a relapse,
then 8, 16, up to 30 s (``Hysteresis``). A feed that keeps turning stale stays reported stale
(CRITICAL) while the frames that are fresh still go out: at most one pair of changes per 30 s. HEARTBEAT goes out at 1 Hz; a state change sends one
early, never closer than ``MIN_HEARTBEAT_GAP_S`` to the previous one.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

from edge_runtime.interfaces.messages import MessageError, PerceptionFrame, decode_perception
from edge_runtime.mavlink.link import mavlink
from edge_runtime.mavlink.sectors import SectorLayout, SectorMapper, SectorReading, detection_positions, is_fresh
from edge_runtime.mavlink.timesync import TimeSync
from edge_runtime.runtime import streams
from edge_runtime.runtime.backoff import Backoff
from edge_runtime.runtime.health import HealthReporter
from edge_runtime.runtime.logs import RateLimitedLog

HEARTBEAT_PERIOD_S = 1.0
MIN_HEARTBEAT_GAP_S = 0.5  # an early HEARTBEAT at a state change keeps at least this from the last one
RECOVER_S = 2.0  # a better state is reported once it held this long (at 6.7 frames/s: 13 frames) ...
MAX_RECOVER_S = 30.0  # ... doubling with each relapse up to this
RELAPSE_FORGOTTEN_S = 60.0  # a better state that lasted this long forgets the relapses before it
TIMESYNC_PERIOD_S = (1.0, 10.0)  # before / after the first answer
RING_RETRY_S = 0.5  # how often to look for the perception ring before perception created it
STATUSTEXT_CHARS = 50  # the text field of one STATUSTEXT
RANK = {"waiting": 0, "ok": 1, "degraded": 2, "stale": 3}

log = logging.getLogger(__name__)
limited = RateLimitedLog(log)


@dataclass(frozen=True)
class FeedState:
    """What the bridge tells the autopilot about perception: level, and why in a few words."""

    level: str  # "waiting" | "ok" | "degraded" | "stale"
    reason: str = ""

    @property
    def system_status(self) -> int:
        return {"waiting": mavlink.MAV_STATE_BOOT, "ok": mavlink.MAV_STATE_ACTIVE}.get(
            self.level, mavlink.MAV_STATE_CRITICAL)

    def statustext(self) -> tuple[int, str]:
        """Severity and the whole text (``statustext_chunks`` splits what is longer than a field)."""
        severity, text = {
            "waiting": (mavlink.MAV_SEVERITY_NOTICE, "waiting for perception"),
            "ok": (mavlink.MAV_SEVERITY_INFO, "perception ok, obstacle feed on"),
            "degraded": (mavlink.MAV_SEVERITY_WARNING, f"degraded: {self.reason}"),
            "stale": (mavlink.MAV_SEVERITY_CRITICAL, f"feed stopped: {self.reason}"),
        }[self.level]
        return severity, f"usv-edge: {text}"


def capture_ns(frame: PerceptionFrame) -> int:
    """The older of the two capture stamps of a frame: its age is that of its oldest part."""
    return min(frame.detections.stamp.mono_ns, frame.grid.stamp.mono_ns)


def feed_state(frame: PerceptionFrame | None, now_ns: int, stale_ms: float) -> FeedState:
    """The state of this instant, before hysteresis."""
    if frame is None:
        return FeedState("waiting", "no perception frame yet")
    if not is_fresh(capture_ns(frame), now_ns, stale_ms):
        return FeedState("stale", f"frames over {stale_ms:g} ms old")  # a fixed text: one change, one message
    if frame.detections.degraded:
        return FeedState("degraded", ", ".join(frame.detections.degraded))
    return FeedState("ok")


@dataclass(frozen=True)
class ObstacleDistance:
    """The fields of one OBSTACLE_DISTANCE, named as the MAVLink message names them."""

    time_usec: int  # the capture, on the autopilot's clock once TIMESYNC answered, on the UTC clock until then
    sensor_type: int
    distances: list[int]
    increment: int  # whole degrees, for receivers that ignore increment_f
    min_distance: int
    max_distance: int
    increment_f: float
    angle_offset: float
    frame: int


def frame_reading(mapper: SectorMapper, frame: PerceptionFrame) -> SectorReading:
    """The sectors of one perception frame: its grid and its ranged detections."""
    return mapper.reading(frame.grid, detection_positions(frame.detections.detections))


def obstacle_distance(frame: PerceptionFrame | None, reading: SectorReading | None, now_ns: int, stale_ms: float,
                      timesync: TimeSync) -> ObstacleDistance | None:
    """What the feed sends for this frame at ``now_ns`` (monotonic): None with no frame or a stale one."""
    if frame is None or reading is None or not is_fresh(capture_ns(frame), now_ns, stale_ms):
        return None
    capture = frame.detections.stamp
    aligned = timesync.to_autopilot_ns(capture.mono_ns)
    return ObstacleDistance(
        (aligned if aligned is not None else capture.wall_ns) // 1000, mavlink.MAV_DISTANCE_SENSOR_RADAR,
        [int(d) for d in reading.distances_cm], max(1, min(255, round(reading.increment_f))),
        reading.min_distance_cm, reading.max_distance_cm, reading.increment_f, reading.angle_offset,
        mavlink.MAV_FRAME_BODY_FRD)


def statustext_chunks(text: str, text_id: int) -> list[tuple[int, int, bytes]]:
    """``(id, chunk_seq, bytes)`` of the STATUSTEXTs that carry ``text`` whole: one with id 0 when it
    fits the 50-byte field, else 50-byte chunks sharing ``text_id`` (1-65535) numbered from 0, the
    way MAVLink 2 lets a receiver join them; a text of an exact multiple of 50 ends with an empty
    chunk, since a chunk shorter than the field (its NUL) is what marks the last one."""
    data = text.encode("ascii", "replace")
    if len(data) <= STATUSTEXT_CHARS:
        return [(0, 0, data)]
    chunks = [data[i:i + STATUSTEXT_CHARS] for i in range(0, len(data), STATUSTEXT_CHARS)]
    if len(chunks[-1]) == STATUSTEXT_CHARS:
        chunks.append(b"")
    return [(text_id, seq, chunk) for seq, chunk in enumerate(chunks[:256])]


class Hysteresis:
    """The reported state: worse at once; better only after it held, with no relapse, for a hold that
    starts at ``RECOVER_S`` and doubles with every relapse up to ``MAX_RECOVER_S`` (the runtime's
    back-off policy); a better state that lasted ``RELAPSE_FORGOTTEN_S`` starts again from
    ``RECOVER_S``. So a feed that keeps relapsing settles into one steady "stale"."""

    def __init__(self, hold_s: float = RECOVER_S, max_hold_s: float = MAX_RECOVER_S) -> None:
        self.reported = FeedState("waiting", "no perception frame yet")
        self.hold_s = hold_s
        self._holds = Backoff(hold_s, max_hold_s, stable_s=RELAPSE_FORGOTTEN_S)
        self._better_since: float | None = None
        self._recovered = False  # the reported state is a recovery that has not relapsed yet

    def update(self, state: FeedState, now: float) -> bool:
        """Take this instant's state; True when the reported state changed."""
        if state == self.reported:
            self._better_since = None
            return False
        if self.reported.level == "waiting":  # the first frame: nothing to hold against
            self._recover(now)
        elif RANK[state.level] > RANK[self.reported.level]:
            if self._recovered:  # one relapse, however many steps worse it goes
                self._recovered = False
                self.hold_s = self._holds.failed(now)
        else:
            if self._better_since is None:
                self._better_since = now
            if now - self._better_since < self.hold_s:
                return False
            self._recover(now)
        self.reported = state
        self._better_since = None
        return True

    def _recover(self, now: float) -> None:
        self._recovered = True
        self._holds.succeeded(now)


class ObstacleFeed:
    """Reads perception, sends on schedule; ``send`` runs a ``mav`` call on the link (or drops it)."""

    def __init__(self, instance: str, layout: SectorLayout, rate_hz: float, stale_ms: float, obstacle_3d: bool,
                 health: HealthReporter, send: Callable[[Callable], None]) -> None:
        self.layout = layout
        self.stale_ms = stale_ms
        self.obstacle_3d = obstacle_3d
        self.health = health
        self._send = send
        self.mapper = SectorMapper(layout)
        self.timesync = TimeSync()
        self.frame: PerceptionFrame | None = None
        self.reading: SectorReading | None = None
        self.hysteresis = Hysteresis()
        self._instant = self.hysteresis.reported
        self._perception = streams.reader(streams.PERCEPTION, instance, RING_RETRY_S)
        self._last_seq = -1
        self._period = 1.0 / rate_hz
        self.next_obstacle = 0.0
        self._next_heartbeat = self._next_timesync = 0.0
        self._last_heartbeat = -math.inf
        self._pending_text: tuple[int, str] | None = self.state.statustext()
        self._text_id = 0

    @property
    def state(self) -> FeedState:
        return self.hysteresis.reported

    def link_opened(self) -> None:
        """Tell the (maybe new) peer where we stand."""
        self._pending_text = self.state.statustext()

    def step(self, now: float) -> None:
        self._read_perception()
        self._update_state(now)
        if now >= self.next_obstacle:
            self.next_obstacle += self._period  # on schedule; after a stall, restart from now
            if self.next_obstacle < now:
                self.next_obstacle = now + self._period
            self._send_obstacles()
        if now >= self._next_heartbeat:
            self._last_heartbeat = now
            self._next_heartbeat = now + HEARTBEAT_PERIOD_S
            status = self.state.system_status
            self._send(lambda mav: mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                      mavlink.MAV_AUTOPILOT_INVALID, 0, 0, status))
        if now >= self._next_timesync:
            self._next_timesync = now + TIMESYNC_PERIOD_S[self.timesync.synced]
            self._send(lambda mav: mav.timesync_send(0, self.timesync.request(time.monotonic_ns())))

    def handle_timesync(self, message) -> None:
        if message.tc1 == 0:  # someone asks us: answer with our clock
            self._send(lambda mav: mav.timesync_send(time.monotonic_ns(), message.ts1))
        elif self.timesync.answer(message.tc1, message.ts1, time.monotonic_ns()):
            self.health.extra["timesync_rtt_ms"] = round(self.timesync.rtt_ns / 1e6, 3)

    def problem(self) -> str:
        """Why the feed is degraded ("" when it is ok or merely degraded upstream)."""
        if self.state.level in ("ok", "degraded"):
            return ""
        return f"obstacle feed off: {self.state.reason or self.state.level}"

    # --- perception and state ----------------------------------------------------------------

    def _read_perception(self) -> None:
        ring = self._perception.ring()
        record = ring.latest(self._last_seq) if ring is not None else None
        if record is None:
            return
        self._last_seq = record.stamp.seq
        try:
            frame = decode_perception(record.payload)
        except MessageError as error:
            self.health.count("bad_frames")
            limited.warning("perception record %d skipped: %s", record.stamp.seq, error)
            return
        self.frame = frame
        self.reading = frame_reading(self.mapper, frame)
        self.health.tick("perception")

    def _update_state(self, now: float) -> None:
        now_ns = time.monotonic_ns()
        instant = feed_state(self.frame, now_ns, self.stale_ms)
        if instant.level == "stale" and self._instant.level != "stale":
            self.health.count("stale_crossings")  # every time the bound is crossed, reported or not
        self._instant = instant
        if self.hysteresis.update(instant, now):
            state = self.state
            level = logging.INFO if state.level == "ok" else logging.WARNING
            age = f" (newest frame {(now_ns - capture_ns(self.frame)) / 1e6:.0f} ms old)" if self.frame else ""
            log.log(level, "perception %s%s%s", state.level, f": {state.reason}" if state.reason else "", age)
            if state.level == "stale":
                self.health.count("feed_stops")
            self._pending_text = state.statustext()
            self._next_heartbeat = max(now, self._last_heartbeat + MIN_HEARTBEAT_GAP_S)  # the new status soon
        if self._pending_text is not None:
            severity, text = self._pending_text
            self._pending_text = None
            self._text_id = self._text_id % 65535 + 1
            for text_id, seq, chunk in statustext_chunks(text, self._text_id):
                self._send(lambda mav, i=text_id, s=seq, c=chunk: mav.statustext_send(severity, c, id=i, chunk_seq=s))

    # --- sending -----------------------------------------------------------------------------

    def _send_obstacles(self) -> None:
        """OBSTACLE_DISTANCE (and the 3-D objects) of the current frame, only while it is fresh."""
        frame, reading = self.frame, self.reading
        message = obstacle_distance(frame, reading, time.monotonic_ns(), self.stale_ms, self.timesync)
        if frame is None or message is None:
            return
        self._send(lambda mav: mav.obstacle_distance_send(**asdict(message)))
        self.health.count("obstacle_distance_sent")
        self.health.tick("obstacle_distance")
        if self.obstacle_3d:
            capture = frame.detections.stamp.mono_ns
            aligned = self.timesync.to_autopilot_ns(capture)
            self._send_objects(frame, (aligned if aligned is not None else capture) // 1_000_000)

    def _send_objects(self, frame: PerceptionFrame, time_boot_ms: int) -> None:
        layout = self.layout
        for index, detection in enumerate(frame.detections.detections):
            if detection.position_body_m is None or detection.range_m is None:
                continue
            if not layout.min_distance_m <= detection.range_m <= layout.max_distance_m:
                continue
            x, y = detection.position_body_m
            height = detection.range_m * math.tan(math.radians(detection.elevation_deg or 0.0))
            self._send(lambda mav, i=index, x=x, y=y, z=-height: mav.obstacle_distance_3d_send(
                time_boot_ms & 0xFFFFFFFF, mavlink.MAV_DISTANCE_SENSOR_RADAR, mavlink.MAV_FRAME_BODY_FRD, i & 0xFFFF,
                x, y, z, layout.min_distance_m, layout.max_distance_m))

    def close(self) -> None:
        self._perception.close()

"""The MAVLink bridge process: the perception ring in, the autopilot's obstacle feed out.

Every loop it reads the newest perception frame, and at ``[mavlink] rate_hz`` sends OBSTACLE_DISTANCE
(sensor radar, frame BODY_FRD, sectors from ``sectors.py``, ``time_usec`` = the capture time on the
autopilot's clock once TIMESYNC answers, on the UTC clock until then) and optionally one
OBSTACLE_DISTANCE_3D per ranged detection. It sends HEARTBEAT at 1 Hz as an onboard controller:
system_status ACTIVE while perception is fresh and healthy, CRITICAL while it is degraded or stale
(BOOT until the first frame), with one STATUSTEXT per change.

Safety: a frame older than ``stale_ms`` (from its capture) is never sent. The stream stops, the
autopilot's own 500 ms timeout fires and it knows the sensor is gone; one STATUSTEXT says why.

Links: a link that cannot be opened, or that raises, is reopened with back-off; a TCP or serial link
whose autopilot falls silent for ``LINK_TIMEOUT_S`` is reopened too. The runtime never restarts for
it. The autopilot's ATTITUDE and GLOBAL_POSITION_INT give the vessel pose, kept in the ``vessel``
stream for the publisher (``interfaces.pose.georeference_detections``).
"""

from __future__ import annotations

import logging
import math
import select
import time
from dataclasses import dataclass, replace

from edge_runtime.config import RuntimeConfig
from edge_runtime.mavlink.link import STREAM_KINDS, LinkUrl, link_fileno, mavlink, open_link, parse_link_url
from edge_runtime.mavlink.sectors import SectorLayout, SectorMapper, SectorReading, detection_positions, is_fresh
from edge_runtime.mavlink.signing import read_signing_key
from edge_runtime.mavlink.timesync import TimeSync
from edge_runtime.interfaces.messages import MessageError, PerceptionFrame, decode_perception
from edge_runtime.interfaces.pose import PoseRecord
from edge_runtime.runtime import streams
from edge_runtime.runtime.health import HealthReporter
from edge_runtime.runtime.lifecycle import stop_requested, wait_for_stop
from edge_runtime.runtime.stamps import Stamp

HEARTBEAT_PERIOD_S = 1.0
TIMESYNC_PERIOD_S = (1.0, 10.0)  # before / after the first answer
LINK_TIMEOUT_S = 3.0  # three missed autopilot heartbeats
BACKOFF_S = (0.5, 5.0)  # first and longest delay before reopening a link
POSE_INTERVAL_US = 200_000  # ATTITUDE and GLOBAL_POSITION_INT asked for at 5 Hz
POSE_WRITE_PERIOD_S = 0.1
RING_RETRY_S = 0.5  # how often to look for the perception ring before perception created it
MAX_WAIT_S = 0.02  # the loop wakes at least this often
STATUSTEXT_CHARS = 50
LOG_EVERY_S = 5.0  # repeated bad frames / packets: one log line per this many seconds

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BridgeSettings:
    """``[mavlink]`` checked and resolved: what the bridge needs and nothing it must re-validate."""

    link: LinkUrl
    source_system: int
    source_component: int
    rate_hz: float
    layout: SectorLayout
    stale_ms: float
    signing_key: bytes | None
    obstacle_3d: bool


def settings_from_config(config: RuntimeConfig) -> BridgeSettings:
    """Check the section before anything opens; ValueError naming the file and the field (``usv-edge
    run``'s preflight calls it at start-up, the bridge calls it again)."""
    section = config.mavlink
    hfov = section.hfov_deg or config.camera.hfov_deg
    try:
        layout = SectorLayout(hfov_deg=hfov, yaw_deg=section.yaw_deg, sectors=section.sectors,
                              min_distance_m=section.min_distance_m, max_distance_m=section.max_distance_m)
    except ValueError as error:
        raise ValueError(f"{config.origin}: [mavlink]: {error}") from None
    try:  # both messages name their field (mavlink.url, mavlink.signing_key_file)
        link = parse_link_url(section.url)
        key = read_signing_key(section.signing_key_file) if section.signing_key_file else None
    except ValueError as error:
        raise ValueError(f"{config.origin}: {error}") from None
    return BridgeSettings(link, section.source_system, section.source_component, section.rate_hz, layout,
                          float(section.stale_ms), key, section.obstacle_3d)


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
        severity, text = {
            "waiting": (mavlink.MAV_SEVERITY_NOTICE, "waiting for perception"),
            "ok": (mavlink.MAV_SEVERITY_INFO, "perception ok, obstacle feed on"),
            "degraded": (mavlink.MAV_SEVERITY_WARNING, f"degraded: {self.reason}"),
            "stale": (mavlink.MAV_SEVERITY_CRITICAL, f"obstacle feed stopped: {self.reason}"),
        }[self.level]
        return severity, f"usv-edge: {text}"[:STATUSTEXT_CHARS]


def capture_ns(frame: PerceptionFrame) -> int:
    """The older of the two capture stamps of a frame: its age is that of its oldest part."""
    return min(frame.detections.stamp.mono_ns, frame.grid.stamp.mono_ns)


def feed_state(frame: PerceptionFrame | None, now_ns: int, stale_ms: float) -> FeedState:
    if frame is None:
        return FeedState("waiting", "no perception frame yet")
    if not is_fresh(capture_ns(frame), now_ns, stale_ms):
        return FeedState("stale", f"perception over {stale_ms:g} ms old")  # a fixed text: one change, one message
    if frame.detections.degraded:
        return FeedState("degraded", ", ".join(frame.detections.degraded))
    return FeedState("ok")


class Bridge:
    """One bridge: call ``step()`` in a loop (``run()`` does), ``close()`` at the end."""

    def __init__(self, settings: BridgeSettings, instance: str, health: HealthReporter) -> None:
        self.settings = settings
        self.instance = instance
        self.health = health
        self.mapper = SectorMapper(settings.layout)
        self.timesync = TimeSync()
        self.connection = None
        self.frame: PerceptionFrame | None = None
        self.reading: SectorReading | None = None
        self.state = feed_state(None, 0, settings.stale_ms)
        self.pose = PoseRecord(mono_ns=0)
        self._perception = streams.reader(streams.PERCEPTION, instance, RING_RETRY_S)
        self._last_seq = -1
        self._pose_ring = streams.open_writer(streams.VESSEL, instance)
        self._pose_seq = self._pose_ring.last_seq + 1
        self._pose_dirty = False
        self._attitude_heard = False
        self._next_pose_write = 0.0
        self._autopilot: tuple[int, int] | None = None  # (system, component) heard since the link opened
        self._autopilot_heard_at = 0.0
        self._link_lost_logged = False
        self._failures = 0
        self._reopen_at = 0.0
        self._period = 1.0 / settings.rate_hz
        self._next_obstacle = self._next_heartbeat = self._next_timesync = 0.0
        self._pending_text: tuple[int, str] | None = self.state.statustext()
        self._last_log: dict[str, float] = {}

    # --- the loop --------------------------------------------------------------------------

    def run(self) -> None:
        while not stop_requested():
            self.step()

    def step(self) -> None:
        now = time.monotonic()
        self._ensure_link(now)
        self._receive(now)
        self._read_perception(now)
        self._update_state()
        if now >= self._next_obstacle:
            self._next_obstacle += self._period  # on schedule; after a stall, restart from now
            if self._next_obstacle < now:
                self._next_obstacle = now + self._period
            self._send_obstacles()
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + HEARTBEAT_PERIOD_S
            self._send_heartbeat()
        if now >= self._next_timesync:
            self._next_timesync = now + TIMESYNC_PERIOD_S[self.timesync.synced]
            self._send(lambda mav: mav.timesync_send(0, self.timesync.request(time.monotonic_ns())))
        self._write_pose(now)
        self.health.beat()
        self._wait(self._next_obstacle - time.monotonic())

    def _wait(self, seconds: float) -> None:
        """Until the next send is due (at most MAX_WAIT_S), waking early when the link has bytes."""
        timeout = min(max(seconds, 0.0), MAX_WAIT_S)
        fd = link_fileno(self.connection) if self.connection is not None else None
        if fd is None:
            time.sleep(timeout)
            return
        try:
            select.select([fd], [], [], timeout)
        except (OSError, ValueError):
            time.sleep(timeout)

    # --- the link --------------------------------------------------------------------------

    def _ensure_link(self, now: float) -> None:
        if self.connection is not None or now < self._reopen_at:
            return
        url = self.settings.link
        try:
            self.connection = open_link(url, self.settings.source_system, self.settings.source_component,
                                        self.settings.signing_key)
        except Exception as error:  # OSError, SerialException, pymavlink's own: all mean "not now"
            self._link_failed(f"cannot open {url.device}: {error}", now)
            return
        self._failures = 0
        self._autopilot = None
        self._autopilot_heard_at = now
        self._link_lost_logged = False
        self.health.count("links_opened")
        log.info("MAVLink link open: %s as system %d component %d%s", url.device, self.settings.source_system,
                 self.settings.source_component, ", signing" if self.settings.signing_key else "")
        self._pending_text = self.state.statustext()  # tell the (maybe new) peer where we stand

    def _link_failed(self, reason: str, now: float) -> None:
        if self.connection is not None:
            try:
                self.connection.close()
            except Exception:  # a broken link may fail to close as well; it is dropped either way
                pass
        self.connection = None
        self._failures += 1
        delay = min(BACKOFF_S[0] * 2 ** (self._failures - 1), BACKOFF_S[1])
        self._reopen_at = now + delay
        self.health.count("link_errors")
        log.warning("MAVLink link %s: %s; reopening in %.1f s", self.settings.link.device, reason, delay)

    def _send(self, send) -> None:
        """Run ``send(mav)`` on the link; a failure closes the link for reopening, never raises."""
        if self.connection is None:
            return
        try:
            send(self.connection.mav)
        except Exception as error:
            self._link_failed(f"send failed: {error}", time.monotonic())

    def _receive(self, now: float) -> None:
        if self.connection is None:
            return
        try:
            for _ in range(200):  # bounded: a flooding peer cannot starve the feed
                message = self.connection.recv_match(blocking=False)
                if message is None:
                    break
                self._handle(message, now)
        except Exception as error:
            self._link_failed(f"receive failed: {error}", now)
            return
        silent = now - self._autopilot_heard_at
        if self._autopilot is not None and silent > LINK_TIMEOUT_S:
            if self.settings.link.kind in STREAM_KINDS:
                self._link_failed(f"no HEARTBEAT from the autopilot for {silent:.1f} s", now)
            elif not self._link_lost_logged:
                self._link_lost_logged = True
                self.health.count("autopilot_lost")
                log.warning("MAVLink: no HEARTBEAT from the autopilot for %.1f s; still sending", silent)

    def _handle(self, message, now: float) -> None:
        kind = message.get_type()
        if kind == "BAD_DATA":
            self.health.count("bad_packets")
            self._log_limited("bad_packets", "MAVLink: skipped bad data (%s)", getattr(message, "reason", "?"))
            return
        source = (message.get_srcSystem(), message.get_srcComponent())
        if kind == "HEARTBEAT":
            if message.autopilot != mavlink.MAV_AUTOPILOT_INVALID and message.type != mavlink.MAV_TYPE_GCS:
                self._heard_autopilot(source, now)
        elif kind == "TIMESYNC":
            if message.tc1 == 0:  # someone asks us: answer with our clock
                self._send(lambda mav: mav.timesync_send(time.monotonic_ns(), message.ts1))
            elif self.timesync.answer(message.tc1, message.ts1, time.monotonic_ns()):
                self.health.extra["timesync_rtt_ms"] = round(self.timesync.rtt_ns / 1e6, 3)
        elif source == self._autopilot and kind in ("ATTITUDE", "GLOBAL_POSITION_INT"):
            self._update_pose(message)

    def _heard_autopilot(self, source: tuple[int, int], now: float) -> None:
        if self._autopilot != source:
            log.info("MAVLink: autopilot heard (system %d component %d)", *source)
            self._autopilot = source
            for message_id in (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
                self._send(lambda mav, m=message_id: mav.command_long_send(
                    source[0], source[1], mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, m, POSE_INTERVAL_US, 0, 0, 0, 0, 0))
        if self._link_lost_logged:
            log.info("MAVLink: autopilot heard again")
            self._link_lost_logged = False
        self._autopilot_heard_at = now
        self.health.tick("autopilot_heartbeat")

    def _update_pose(self, message) -> None:
        """ATTITUDE gives the heading when it comes (yaw, at its rate); GLOBAL_POSITION_INT's coarser
        ``hdg`` only stands in while no ATTITUDE was heard."""
        if message.get_type() == "ATTITUDE":
            self._attitude_heard = True
            self.pose = replace(self.pose, roll_deg=math.degrees(message.roll), pitch_deg=math.degrees(message.pitch),
                                heading_deg=math.degrees(message.yaw) % 360.0)
        else:
            heading = self.pose.heading_deg
            if not self._attitude_heard and message.hdg != 65535:  # UINT16_MAX: heading unknown
                heading = message.hdg / 100.0
            self.pose = replace(self.pose, lat_deg=message.lat / 1e7, lon_deg=message.lon / 1e7,
                                alt_m=message.alt / 1000.0, ground_speed_mps=math.hypot(message.vx, message.vy) / 100.0,
                                heading_deg=heading)
        self.pose = replace(self.pose, mono_ns=time.monotonic_ns(), autopilot_system=self._autopilot[0])
        self._pose_dirty = True

    def _write_pose(self, now: float) -> None:
        if self._pose_dirty and now >= self._next_pose_write:
            self._pose_ring.write(self.pose.to_json(), Stamp(self._pose_seq, self.pose.mono_ns, time.time_ns()))
            self._pose_seq += 1
            self._pose_dirty = False
            self._next_pose_write = now + POSE_WRITE_PERIOD_S

    # --- perception ------------------------------------------------------------------------

    def _read_perception(self, now: float) -> None:
        ring = self._perception.ring()
        record = ring.latest(self._last_seq) if ring is not None else None
        if record is None:
            return
        self._last_seq = record.stamp.seq
        try:
            frame = decode_perception(record.payload)
        except MessageError as error:
            self.health.count("bad_frames")
            self._log_limited("bad_frames", "perception record %d skipped: %s", record.stamp.seq, error)
            return
        self.frame = frame
        self.reading = self.mapper.reading(frame.grid, detection_positions(frame.detections.detections))
        self.health.tick("perception")

    def _update_state(self) -> None:
        now_ns = time.monotonic_ns()
        state = feed_state(self.frame, now_ns, self.settings.stale_ms)
        if state != self.state:
            level = logging.INFO if state.level == "ok" else logging.WARNING
            age = f" (newest frame {(now_ns - capture_ns(self.frame)) / 1e6:.0f} ms old)" if self.frame else ""
            log.log(level, "perception %s%s%s", state.level, f": {state.reason}" if state.reason else "", age)
            if state.level == "stale":
                self.health.count("feed_stops")
            self.state = state
            self._pending_text = state.statustext()
            self._send_heartbeat()  # the new system_status at once, not up to a second later
        if self.connection is not None and self._pending_text is not None:
            severity, text = self._pending_text
            self._pending_text = None
            self._send(lambda mav: mav.statustext_send(severity, text.encode()))
        if self.connection is None:
            self.health.set_state("degraded", f"MAVLink link {self.settings.link.device} down")
        elif self.state.level in ("ok", "degraded"):
            self.health.set_state("ok")
        else:
            self.health.set_state("degraded", f"obstacle feed off: {self.state.reason or self.state.level}")

    # --- sending ---------------------------------------------------------------------------

    def _send_heartbeat(self) -> None:
        status = self.state.system_status
        self._send(lambda mav: mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                                  0, 0, status))

    def _send_obstacles(self) -> None:
        """OBSTACLE_DISTANCE (and the 3-D objects) of the current frame, only while it is fresh."""
        frame, reading = self.frame, self.reading
        if self.connection is None or frame is None or reading is None:
            return
        if not is_fresh(capture_ns(frame), time.monotonic_ns(), self.settings.stale_ms):
            return
        capture = frame.detections.stamp
        aligned = self.timesync.to_autopilot_ns(capture.mono_ns)
        time_usec = (aligned if aligned is not None else capture.wall_ns) // 1000
        distances = [int(d) for d in reading.distances_cm]
        increment = max(1, min(255, round(reading.increment_f)))  # for receivers that ignore increment_f
        self._send(lambda mav: mav.obstacle_distance_send(
            time_usec, mavlink.MAV_DISTANCE_SENSOR_RADAR, distances, increment, reading.min_distance_cm,
            reading.max_distance_cm, reading.increment_f, reading.angle_offset, mavlink.MAV_FRAME_BODY_FRD))
        self.health.count("obstacle_distance_sent")
        self.health.tick("obstacle_distance")
        if self.settings.obstacle_3d:
            self._send_objects(frame, (aligned if aligned is not None else capture.mono_ns) // 1_000_000)

    def _send_objects(self, frame: PerceptionFrame, time_boot_ms: int) -> None:
        layout = self.settings.layout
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

    # --- the rest --------------------------------------------------------------------------

    def _log_limited(self, key: str, message: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last_log.get(key, -math.inf) >= LOG_EVERY_S:
            self._last_log[key] = now
            log.warning(message + " (%d so far)", *args, self.health.counters.get(key, 0))

    def close(self) -> None:
        if self.connection is not None:
            try:
                self.connection.close()
            except Exception:
                pass
            self.connection = None
        self._perception.close()
        self._pose_ring.close()


def main(config: RuntimeConfig, instance: str, name: str) -> None:
    """The process entry of the table (``edge_runtime.mavlink.bridge:main``)."""
    health = HealthReporter(instance, name)
    try:
        try:
            settings = settings_from_config(config)
        except ValueError as error:  # a bad key file or layout: say so and stay down, never send unsigned
            log.error("MAVLink bridge not started: %s", error)
            health.set_state("failed", str(error))
            while not wait_for_stop(0.2):
                health.beat()
            return
        bridge = Bridge(settings, instance, health)
        try:
            bridge.run()
        finally:
            bridge.close()
    finally:
        health.close()

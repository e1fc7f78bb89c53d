"""The autopilot as the bridge hears it: which one it is, whether it is heard, and the vessel pose.

Only the configured autopilot counts (``[mavlink] autopilot_system`` / ``autopilot_component``,
ArduPilot's ``MAV_SYSID`` and component 1 by default): its HEARTBEAT keeps the link alive and its
ATTITUDE and GLOBAL_POSITION_INT give the pose kept in the ``vessel`` ring for the publisher. A
HEARTBEAT of any other autopilot (a second vehicle on the radio, a wrong ``MAV_SYSID``, a spoofer) is
counted and reported, "another autopilot appeared", and never moves the pose. Without signing, a
spoofer that claims the configured ids is indistinguishable from the autopilot: sign the link.

Health reasons (fixed texts, the numbers are in counters, so a reason changes only with the state):
not hearing the configured autopilot, and whether what did arrive failed the signature check.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import replace

from edge_runtime.interfaces.pose import PoseRecord
from edge_runtime.mavlink.link import LINK_TIMEOUT_S, mavlink
from edge_runtime.runtime import streams
from edge_runtime.runtime.health import HealthReporter
from edge_runtime.runtime.logs import RateLimitedLog
from edge_runtime.runtime.stamps import Stamp

POSE_INTERVAL_US = 200_000  # ATTITUDE and GLOBAL_POSITION_INT asked for at 5 Hz
POSE_WRITE_PERIOD_S = 0.1
OTHER_AUTOPILOT_HOLD_S = 10.0  # another autopilot's HEARTBEAT keeps the health degraded this long
OTHERS_LISTED = 8  # other autopilots named in the health record at most

log = logging.getLogger(__name__)
limited = RateLimitedLog(log)


def is_autopilot_heartbeat(message) -> bool:
    """A HEARTBEAT of a flight controller, not of a ground station or a companion computer."""
    return message.autopilot != mavlink.MAV_AUTOPILOT_INVALID and message.type != mavlink.MAV_TYPE_GCS


class AutopilotTracker:
    """Feed it every message (``handle``); it keeps the pose ring and says what to report."""

    def __init__(self, system: int, component: int, instance: str, health: HealthReporter,
                 send: Callable[[Callable], None], simulated: bool = False) -> None:
        self.expected = (system, component)
        self.name = f"system {system} component {component}" + (" (simulated)" if simulated else "")
        self.health = health
        self._send = send
        self.heard = False  # its HEARTBEAT arrived since the link opened
        self.heard_at = 0.0
        self.pose = PoseRecord(mono_ns=0)
        self._attitude_heard = False
        self._others: dict[tuple[int, int], float] = {}  # other autopilots -> when last heard
        self._ring = streams.open_writer(streams.VESSEL, instance)
        self._seq = self._ring.last_seq + 1
        self._dirty = False
        self._next_write = 0.0

    def link_opened(self, now: float) -> None:
        """A (maybe new) peer: hear the autopilot again before trusting it; silence counts from now."""
        self.heard = False
        self.heard_at = now

    def silent_s(self, now: float) -> float:
        return now - self.heard_at

    def handle(self, message, now: float) -> None:
        kind = message.get_type()
        source = (message.get_srcSystem(), message.get_srcComponent())
        if kind == "HEARTBEAT" and is_autopilot_heartbeat(message):
            if source == self.expected:
                self._heard(now)
            else:
                self._other(source, now)
        elif source == self.expected and self.heard and kind in ("ATTITUDE", "GLOBAL_POSITION_INT"):
            self._update_pose(message)

    def _heard(self, now: float) -> None:
        if not self.heard:
            log.info("MAVLink: autopilot heard (%s)", self.name)
            self.heard = True
            for message_id in (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
                self._send(lambda mav, m=message_id: mav.command_long_send(
                    *self.expected, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, m, POSE_INTERVAL_US, 0, 0, 0, 0, 0))
        self.heard_at = now
        self.health.tick("autopilot_heartbeat")

    def _other(self, source: tuple[int, int], now: float) -> None:
        self.health.count("other_autopilot_heartbeats")
        if source not in self._others:
            limited.warning("MAVLink: another autopilot appeared: system %d component %d; ignored, only %s "
                            "([mavlink] autopilot_system / autopilot_component) is trusted", *source, self.name)
        self._others[source] = now
        recent = sorted(self._others, key=self._others.get, reverse=True)[:OTHERS_LISTED]
        self._others = {key: self._others[key] for key in recent}
        self.health.extra["other_autopilots"] = [f"system {s} component {c}" for s, c in recent]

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
        self.pose = replace(self.pose, mono_ns=time.monotonic_ns(), autopilot_system=self.expected[0])
        self._dirty = True

    def write_pose(self, now: float) -> None:
        """The newest pose into the ring, at most every ``POSE_WRITE_PERIOD_S``."""
        if self._dirty and now >= self._next_write:
            self._ring.write(self.pose.to_json(), Stamp(self._seq, self.pose.mono_ns, time.time_ns()))
            self._seq += 1
            self._dirty = False
            self._next_write = now + POSE_WRITE_PERIOD_S

    def problem(self, now: float, signature_rejected: bool) -> str:
        """Why the autopilot side is degraded ("" when it is not). ``signature_rejected``: packets
        failed the signature check since the autopilot was last heard."""
        timed_out = self.silent_s(now) > LINK_TIMEOUT_S
        self.health.extra["autopilot"] = f"{self.name}: {'not heard' if timed_out or not self.heard else 'heard'}"
        if timed_out:
            if signature_rejected:
                return f"autopilot {self.name} not heard: packets arrive but fail the signature check"
            return f"autopilot {self.name} not heard"
        if any(now - seen <= OTHER_AUTOPILOT_HOLD_S for seen in self._others.values()):
            return f"another autopilot appeared ({self.health.extra['other_autopilots'][0]}); ignored"
        return ""

    def close(self) -> None:
        self._ring.close()

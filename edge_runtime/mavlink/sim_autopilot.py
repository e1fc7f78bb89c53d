"""A simulated autopilot for the embedded default (``[mavlink] sim_autopilot = true``).

Why: the bridge trusts only the configured autopilot and is degraded while it does not hear it, and
the embedded default (`make run`, no hardware) has none. This process plays ArduPilot Rover on the
loopback so the demo shows "ok" when everything works and runs the whole MAVLink path: it binds the
port the bridge sends to (``udpout:H:P`` -> ``udpin:H:P``; for a bridge on ``udpin`` it sends to
it), and as ``autopilot_system`` / ``autopilot_component``

- sends HEARTBEAT at 1 Hz (a surface boat, ArduPilot), ATTITUDE and GLOBAL_POSITION_INT at 10 Hz
  or at the interval the bridge asks for with MAV_CMD_SET_MESSAGE_INTERVAL (acknowledged);
- answers TIMESYNC on its own boot clock, signs with the bridge's key when one is set (and, as
  the bridge, takes only what is signed with it);
- counts the OBSTACLE_DISTANCE it receives and logs once a minute the rate and the nearest sector.

Pose: with ``camera.driver = "sim"`` the synthetic world's own vessel, which heads along the world's
+Z (taken as north; it never yaws or rolls) at each scene's speed, from ``SIM_ORIGIN_DEG`` (a
point on open water picked for the demo: the world has no geography). Its clock starts with this process, not with the
sensors', so the pose may be a second or two of travel off the camera's. With any other driver:
``SIM_ORIGIN_DEG``, at rest.

It can never stand in for a real autopilot: the configuration refuses it unless ``mavlink.url`` is
a loopback UDP address, the bridge calls the autopilot it hears "(simulated)", and this process's
health record says so too. A port another program holds (a second runtime, SITL, a ground station)
is reported, not shared.
"""

from __future__ import annotations

import errno
import logging
import math
import socket
import time

from edge_runtime.config import CameraConfig, RuntimeConfig
from edge_runtime.interfaces.pose import EARTH_RADIUS_M
from edge_runtime.mavlink.bridge import settings_from_config
from edge_runtime.mavlink.link import Link, LinkUrl, mavlink
from edge_runtime.runtime.health import HealthReporter
from edge_runtime.runtime.lifecycle import stop_requested, wait_for_stop
from edge_runtime.runtime.logs import RateLimitedLog

PEER_SCHEME = {"udpout": "udpin", "udpin": "udpout"}  # the bridge's link kind -> ours
SIM_ORIGIN_DEG = (52.5, 5.2)  # where the simulated vessel starts (lat, lon): open water, the Markermeer
HEARTBEAT_PERIOD_S = 1.0
POSE_PERIOD_S = 0.1  # ATTITUDE and GLOBAL_POSITION_INT until the bridge asks for another interval
SUMMARY_PERIOD_S = 60.0
PORT_RETRY_S = 5.0  # how often a taken port is tried again
MAX_WAIT_S = 0.05
POSE_MESSAGES = {mavlink.MAVLINK_MSG_ID_ATTITUDE: "ATTITUDE",
                 mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "GLOBAL_POSITION_INT"}

log = logging.getLogger(__name__)
limited = RateLimitedLog(log, window_s=60.0)


def peer_link(bridge: LinkUrl) -> LinkUrl:
    """Our end of the bridge's link: the same host and port, the other direction."""
    if bridge.kind not in PEER_SCHEME:
        raise ValueError(f"mavlink.url = {bridge.device!r}: the simulated autopilot plays only a udpout or udpin link")
    return LinkUrl(PEER_SCHEME[bridge.kind], f"{PEER_SCHEME[bridge.kind]}:{bridge.device.partition(':')[2]}")


def port_taken(link: LinkUrl) -> bool:
    """Another socket holds the UDP port we would bind. pymavlink binds with SO_REUSEADDR, which
    would share the port silently; a bind without it fails while anyone holds the port."""
    if link.kind != "udpin":
        return False
    host, _, port = link.device.partition(":")[2].rpartition(":")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.bind((host, int(port)))
        except OSError as error:
            return error.errno == errno.EADDRINUSE
    return False


class VesselTrack:
    """The simulated vessel's distance north of ``SIM_ORIGIN_DEG`` and speed, ``t`` s after start."""

    def __init__(self, camera: CameraConfig) -> None:
        self.options = camera.sim
        self.world = None
        if camera.driver == "sim":
            from edge_runtime.drivers.sim import world_for  # the synthetic world only where it runs

            self.world = world_for(camera)
        self._scene, self._speed, self._before_m = -1, 0.0, 0.0  # the current scene, its speed, metres before it

    def at(self, t: float) -> tuple[float, float]:
        """(metres north, m/s north); scenes follow each other as in the sim driver."""
        if self.world is None:
            return 0.0, 0.0
        scene_s = self.options.scene_s
        scene = int(t // scene_s)
        while self._scene < scene:
            self._before_m += self._speed * scene_s if self._scene >= 0 else 0.0
            self._scene += 1
            self._speed = self.world.live(scene_s, scene=self.options.scene + self._scene).scene.ego_speed
        return self._before_m + self._speed * (t - scene * scene_s), self._speed


class ObstacleTally:
    """The OBSTACLE_DISTANCE received over one summary period, and its nearest sector."""

    def __init__(self, now: float) -> None:
        self.since, self.count = now, 0
        self.nearest: tuple[float, float] | None = None  # (metres, degrees from the bow)

    def add(self, message) -> None:
        self.count += 1
        step = message.increment_f or float(message.increment)
        for index, distance_cm in enumerate(message.distances):
            if message.min_distance <= distance_cm <= message.max_distance:  # not unknown (65535) or clear (max + 1)
                if self.nearest is None or distance_cm / 100.0 < self.nearest[0]:
                    self.nearest = (distance_cm / 100.0, message.angle_offset + index * step)

    def summary(self, now: float) -> str:
        seconds = max(now - self.since, 1e-9)
        nearest = (f"nearest {self.nearest[0]:.1f} m at {self.nearest[1]:+.1f} deg" if self.nearest
                   else "no sector held an obstacle")
        return f"{self.count} OBSTACLE_DISTANCE in {seconds:.0f} s ({self.count / seconds:.2f} Hz), {nearest}"


class SimAutopilot:
    """One simulated autopilot: ``step()`` in a loop, ``close()`` at the end."""

    def __init__(self, config: RuntimeConfig, health: HealthReporter) -> None:
        settings = settings_from_config(config)
        self.system, self.component = settings.autopilot
        self.health = health
        self.url = peer_link(settings.link)
        self.link = Link(self.url, self.system, self.component, settings.signing_key, health)
        self.track = VesselTrack(config.camera)
        self.boot = time.monotonic()
        self.intervals = dict.fromkeys(POSE_MESSAGES, POSE_PERIOD_S)  # message id -> seconds (0 = off)
        self._next_pose = dict.fromkeys(POSE_MESSAGES, 0.0)
        self._next_heartbeat = 0.0
        self._retry_at = 0.0
        self.tally = ObstacleTally(self.boot)
        self.what = (f"simulated autopilot (system {self.system} component {self.component}) on "
                     f"{self.url.device}, not a real vehicle")

    def step(self) -> None:
        now = time.monotonic()
        if not self.link.up and now >= self._retry_at:
            self._open(now)
        for message in self.link.receive(now):
            self._handle(message)
        if self.link.up:
            self._send_due(now)
        if now - self.tally.since >= SUMMARY_PERIOD_S:
            log.info("%s", self.tally.summary(now))
            self.tally = ObstacleTally(now)
        self.health.beat()
        self.link.wait(MAX_WAIT_S)

    def _open(self, now: float) -> None:
        if port_taken(self.url):
            self._retry_at = now + PORT_RETRY_S
            reason = (f"{self.url.device} is taken by another program (a second usv-edge, SITL or a ground "
                      "station?); not sharing it")
            self.health.set_state("degraded", reason)
            limited.warning("simulated autopilot: %s", reason)
            return
        if self.link.ensure(now):
            self.health.set_state("ok", self.what)

    def _send_due(self, now: float) -> None:
        mav_send = self.link.send
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + HEARTBEAT_PERIOD_S
            mav_send(lambda mav: mav.heartbeat_send(
                mavlink.MAV_TYPE_SURFACE_BOAT, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, mavlink.MAV_STATE_ACTIVE))
            self.health.count("heartbeats_sent")
        north_m, speed = self.track.at(now - self.boot)
        boot_ms = int((now - self.boot) * 1000) & 0xFFFFFFFF
        lat = SIM_ORIGIN_DEG[0] + math.degrees(north_m / EARTH_RADIUS_M)
        for message_id, interval in self.intervals.items():
            if interval <= 0 or now < self._next_pose[message_id]:
                continue
            self._next_pose[message_id] = now + interval
            if message_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
                mav_send(lambda mav: mav.attitude_send(boot_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            else:
                mav_send(lambda mav: mav.global_position_int_send(
                    boot_ms, round(lat * 1e7), round(SIM_ORIGIN_DEG[1] * 1e7), 0, 0, round(speed * 100), 0, 0, 0))

    def _handle(self, message) -> None:
        kind = message.get_type()
        if kind == "OBSTACLE_DISTANCE":
            self.tally.add(message)
            if self.health.counters.get("obstacle_distance_received", 0) == 0:
                log.info("simulated autopilot: first OBSTACLE_DISTANCE %.1f s after start", time.monotonic() - self.boot)
            self.health.count("obstacle_distance_received")
            self.health.tick("obstacle_distance")
            if self.tally.nearest is not None:
                self.health.extra["nearest_m_deg"] = [round(v, 2) for v in self.tally.nearest]
        elif kind == "TIMESYNC" and message.tc1 == 0:  # a request: our clock, their stamp back
            boot_ns = time.monotonic_ns() - int(self.boot * 1e9)
            self.link.send(lambda mav: mav.timesync_send(boot_ns, message.ts1))
            self.health.count("timesync_answered")
        elif kind == "COMMAND_LONG" and (message.target_system, message.target_component) == (self.system,
                                                                                             self.component):
            self._command(message)
        elif kind == "BAD_DATA":
            self.health.count("bad_packets")

    def _command(self, message) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for the pose messages (param2 in us: -1 off, 0 default);
        every other command is answered unsupported."""
        result = mavlink.MAV_RESULT_UNSUPPORTED
        message_id = int(message.param1)
        if message.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and message_id in POSE_MESSAGES:
            interval_us = message.param2
            self.intervals[message_id] = POSE_PERIOD_S if interval_us == 0 else max(interval_us, 0) / 1e6
            self.health.extra[f"{POSE_MESSAGES[message_id].lower()}_hz"] = (
                round(1 / self.intervals[message_id], 2) if self.intervals[message_id] else 0)
            result = mavlink.MAV_RESULT_ACCEPTED
        source = (message.get_srcSystem(), message.get_srcComponent())
        self.link.send(lambda mav: mav.command_ack_send(message.command, result, 0, 0, *source))
        self.health.count("commands_answered")

    def close(self) -> None:
        self.link.close()


def main(config: RuntimeConfig, instance: str, name: str) -> None:
    """The process entry of the table (``edge_runtime.mavlink.sim_autopilot:main``)."""
    health = HealthReporter(instance, name)
    try:
        try:
            autopilot = SimAutopilot(config, health)
        except ValueError as error:  # preflight checked the same: only a config built around it gets here
            log.error("simulated autopilot not started: %s", error)
            health.set_state("failed", str(error))
            while not wait_for_stop(0.2):
                health.beat()
            return
        try:
            while not stop_requested():
                autopilot.step()
        finally:
            autopilot.close()
    finally:
        health.close()

"""The MAVLink bridge as a real spawned process, fed through a real perception ring, talking to a
real pymavlink peer on 127.0.0.1 that plays the autopilot."""

from __future__ import annotations

import logging
import math
import multiprocessing
import os
import socket
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from edge_runtime.config import config_from_toml
from edge_runtime.interfaces.pose import VesselPoseReader
from edge_runtime.mavlink.link import mavlink, mavutil
from edge_runtime.mavlink.sectors import SectorLayout
from edge_runtime.interfaces.messages import FREE, OCCUPIED, Detection, DetectionsMsg, GridMsg, TimeStamp, encode_perception
from edge_runtime.runtime.health import read_health
from edge_runtime.runtime.shm import LatestRing, ring_name, unlink_instance
from edge_runtime.runtime.stamps import Stamp
from edge_runtime.runtime.supervisor import child_main

HFOV, MAX_RANGE = 90.0, 40.0
LAYOUT = SectorLayout(hfov_deg=HFOV, sectors=72, min_distance_m=1.0, max_distance_m=MAX_RANGE)
OBSTACLE_RANGE, OBSTACLE_BEARING = 22.0, 17.0
CLOCK_OFFSET_NS = 7_000_000_000  # the fake autopilot's clock runs 7 s ahead of ours
pytestmark = pytest.mark.timeout(120)


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def scene_frame(seq: int, stamp: Stamp, degraded: tuple[str, ...] = ()) -> bytes:
    """Open water seen out to 50 m ahead and 30 m each side, with one buoy-sized obstacle (1 m
    across) at a known bearing and range, detected and ranged by radar."""
    cell, ahead, side = 0.5, 50.0, 30.0
    cells = np.full((round(ahead / cell), round(2 * side / cell)), FREE, np.uint8)
    b = math.radians(OBSTACLE_BEARING)
    x, y = OBSTACLE_RANGE * math.cos(b), OBSTACLE_RANGE * math.sin(b)
    xs, ys = np.meshgrid(np.arange(0.0, ahead, cell) + cell / 2, np.arange(-side, side, cell) + cell / 2, indexing="ij")
    cells[np.hypot(xs - x, ys - y) <= 0.5] = OCCUPIED
    time_stamp = TimeStamp(stamp.mono_ns, stamp.wall_ns)
    grid = GridMsg(seq, time_stamp, cell, 0.0, ahead, -side, side, cells)
    buoy = Detection(1, "buoy", 0.9, (600.0, 300.0, 640.0, 340.0), OBSTACLE_RANGE, OBSTACLE_BEARING, -0.2, 3.0,
                     (x, y), "radar", 7)
    detections = DetectionsMsg(seq, time_stamp, seq, [seq], {"total": 30.0}, list(degraded), [buoy])
    return encode_perception(detections, grid)


@dataclass
class Rig:
    """One runtime instance: the perception ring the test writes, the bridge process, its config."""

    instance: str
    ring: LatestRing
    process: multiprocessing.process.BaseProcess
    written: list[Stamp] = field(default_factory=list)

    def write(self, degraded: tuple[str, ...] = ()) -> Stamp:
        stamp = Stamp.now(len(self.written))
        self.ring.write(scene_frame(stamp.seq, stamp, degraded), stamp)
        self.written.append(stamp)
        return stamp


def start_bridge(url: str, extra: str = "") -> Rig:
    instance = f"t{os.getpid()}_{uuid.uuid4().hex[:8]}"
    config = config_from_toml(
        f'[mavlink]\nurl = "{url}"\nrate_hz = 20.0\nhfov_deg = {HFOV}\nmax_distance_m = {MAX_RANGE}\n'
        f"min_distance_m = 1.0\nobstacle_3d = true\n{extra}", "test.toml")
    ring = LatestRing(ring_name(instance, "perception"), 128 * 1024, 4, create=True)
    process = multiprocessing.get_context("spawn").Process(
        target=child_main, args=("edge_runtime.mavlink.bridge:main", config, instance, "mavlink", logging.INFO))
    process.start()
    return Rig(instance, ring, process)


def stop_bridge(rig: Rig) -> None:
    rig.process.terminate()
    rig.process.join(5)
    assert rig.process.exitcode == 0, f"bridge exit code {rig.process.exitcode}"
    rig.ring.close()
    unlink_instance(rig.instance)


class Autopilot:
    """The peer: answers TIMESYNC on a clock CLOCK_OFFSET_NS ahead, sends HEARTBEAT, ATTITUDE and
    GLOBAL_POSITION_INT like ArduPilot, and keeps what the bridge sent with its arrival time."""

    def __init__(self, url: str, key: bytes | None = None) -> None:
        self.url, self.key = url, key
        self.received: list[tuple[float, object]] = []
        self.open()

    def open(self) -> None:
        self.link = mavutil.mavlink_connection(self.url, source_system=1, source_component=1, dialect="ardupilotmega")
        if self.key is not None:
            self.link.setup_signing(self.key, sign_outgoing=True)
        self._next_beat = 0.0

    def close(self) -> None:
        self.link.close()

    def pump(self, seconds: float, until=None) -> list[tuple[float, object]]:
        """Receive (and act the autopilot) for up to ``seconds``; stop early once ``until(msg)``."""
        end = time.monotonic() + seconds
        got = []
        while time.monotonic() < end:
            now = time.monotonic()
            if now >= self._next_beat and self.received:  # the bridge's address is known once it sent
                self._next_beat = now + 0.5
                mav = self.link.mav
                mav.heartbeat_send(mavlink.MAV_TYPE_SURFACE_BOAT, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                   mavlink.MAV_STATE_ACTIVE)
                mav.attitude_send(1000, 0.01, -0.02, math.radians(90.0), 0, 0, 0)
                mav.global_position_int_send(1000, int(52.0 * 1e7), int(4.0 * 1e7), 1500, 500, 100, 0, 0, 9000)
            message = self.link.recv_match(blocking=True, timeout=0.02)
            if message is None:
                continue
            if message.get_type() == "TIMESYNC" and message.tc1 == 0:
                self.link.mav.timesync_send(time.monotonic_ns() + CLOCK_OFFSET_NS, message.ts1)
            entry = (time.monotonic(), message)
            self.received.append(entry)
            got.append(entry)
            if until is not None and until(message):
                break
        return got


def of_type(entries: list[tuple[float, object]], kind: str) -> list:
    return [m for _, m in entries if m.get_type() == kind]


@pytest.fixture
def udp_rig() -> Iterator[tuple[Rig, Autopilot]]:
    port = free_port()
    autopilot = Autopilot(f"udpin:127.0.0.1:{port}")
    rig = start_bridge(f"udpout:127.0.0.1:{port}")
    yield rig, autopilot
    stop_bridge(rig)
    autopilot.close()


def feed(rig: Rig, autopilot: Autopilot, seconds: float, degraded: tuple[str, ...] = ()) -> None:
    """Perception at 20 Hz for ``seconds`` while the autopilot listens."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rig.write(degraded)
        autopilot.pump(0.05)


def test_heartbeat_and_obstacle_distance_put_the_obstacle_in_its_sector(udp_rig: tuple[Rig, Autopilot]) -> None:
    rig, autopilot = udp_rig
    autopilot.pump(20.0, until=lambda m: m.get_type() == "HEARTBEAT")  # the spawned bridge is up
    feed(rig, autopilot, 2.5)
    got = autopilot.received

    beats = of_type(got, "HEARTBEAT")
    assert beats and all(b.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER for b in beats)
    assert all(b.autopilot == mavlink.MAV_AUTOPILOT_INVALID for b in beats)
    assert all(b.get_srcComponent() == 196 and b.get_srcSystem() == 1 for b in beats)
    assert beats[-1].system_status == mavlink.MAV_STATE_ACTIVE
    assert beats[-1].get_msgbuf()[0] == 0xFD, "MAVLink 2 framing"

    obstacles = of_type(got, "OBSTACLE_DISTANCE")
    arrivals = [t for t, m in got if m.get_type() == "OBSTACLE_DISTANCE"]
    assert len(obstacles) >= 20 and (len(arrivals) - 1) / (arrivals[-1] - arrivals[0]) >= 10.0
    last = obstacles[-1]
    assert last.sensor_type == mavlink.MAV_DISTANCE_SENSOR_RADAR and last.frame == mavlink.MAV_FRAME_BODY_FRD
    assert last.increment_f == pytest.approx(HFOV / 72) and last.angle_offset == pytest.approx(LAYOUT.angle_offset_deg)
    assert last.min_distance == 100 and last.max_distance == 4000
    distances = np.array(last.distances)
    hit = np.flatnonzero(distances <= last.max_distance)
    expected = int(LAYOUT.sector_of(np.array([OBSTACLE_BEARING]))[0])
    nearest = int(np.argmin(distances))
    assert abs(nearest - expected) <= 1, (nearest, expected)
    assert abs(distances[nearest] / 100.0 - OBSTACLE_RANGE) <= 0.05 * OBSTACLE_RANGE
    # the 1 m buoy spans 2.6 degrees: its sectors and one more each side, nothing else
    half_width = math.degrees(math.atan2(0.5, OBSTACLE_RANGE)) + LAYOUT.increment_deg
    assert np.abs(hit - expected).max() <= math.ceil(half_width / LAYOUT.increment_deg), (hit, expected)
    assert np.abs(distances[hit] / 100.0 - OBSTACLE_RANGE).max() <= 0.05 * OBSTACLE_RANGE
    far = np.setdiff1d(np.arange(72), np.arange(expected - 4, expected + 5))
    assert (distances[far] == last.max_distance + 1).all(), "open water seen out to max range is clear"

    # time_usec: the capture time on the autopilot's clock once TIMESYNC has answered
    captures = np.array([s.mono_ns for s in rig.written])
    aligned = [abs(m.time_usec * 1000 - CLOCK_OFFSET_NS - captures).min() for m in obstacles[-5:]]
    assert max(aligned) < 5_000_000, aligned

    objects = of_type(got, "OBSTACLE_DISTANCE_3D")
    assert objects and objects[-1].frame == mavlink.MAV_FRAME_BODY_FRD
    assert math.hypot(objects[-1].x, objects[-1].y) == pytest.approx(OBSTACLE_RANGE, rel=1e-4)
    assert objects[-1].z < 0  # 3 degrees above the water: up is negative in FRD

    texts = [m.text for m in of_type(got, "STATUSTEXT")]
    assert any("perception ok" in t for t in texts), texts
    intervals = {int(m.param1) for m in of_type(got, "COMMAND_LONG")
                 if m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL}
    assert intervals == {mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT}

    with VesselPoseReader(rig.instance) as reader:
        pose = reader.latest()
    assert pose is not None and pose.lat_deg == pytest.approx(52.0) and pose.lon_deg == pytest.approx(4.0)
    assert pose.heading_deg == pytest.approx(90.0) and pose.autopilot_system == 1


def test_stale_perception_stops_the_stream_within_400_ms_and_says_so(udp_rig: tuple[Rig, Autopilot]) -> None:
    rig, autopilot = udp_rig
    autopilot.pump(20.0, until=lambda m: m.get_type() == "HEARTBEAT")
    feed(rig, autopilot, 1.0)
    last_capture = rig.written[-1].mono_ns / 1e9
    after = autopilot.pump(1.5)
    sent_after = [t for t, m in after if m.get_type() == "OBSTACLE_DISTANCE"]
    assert sent_after, "the last fresh frame is still sent until it turns stale"
    assert sent_after[-1] - last_capture <= 0.4, f"stream ran {sent_after[-1] - last_capture:.3f} s past the capture"
    stopped = [m.text for m in of_type(after, "STATUSTEXT") if "feed stopped" in m.text]
    assert len(stopped) == 1, [m.text for m in of_type(after, "STATUSTEXT")]
    assert of_type(after, "HEARTBEAT")[-1].system_status == mavlink.MAV_STATE_CRITICAL

    feed(rig, autopilot, 1.0, degraded=("radar_lost",))  # fresh again, but degraded: sent, status CRITICAL
    resumed = [m for t, m in autopilot.received if m.get_type() == "OBSTACLE_DISTANCE" and t > sent_after[-1] + 1.0]
    assert resumed
    recent = autopilot.received[-40:]
    assert of_type(recent, "HEARTBEAT")[-1].system_status == mavlink.MAV_STATE_CRITICAL
    assert any("radar_lost" in m.text for m in of_type(autopilot.received, "STATUSTEXT"))


def test_never_sends_a_frame_that_arrives_already_stale(udp_rig: tuple[Rig, Autopilot]) -> None:
    rig, autopilot = udp_rig
    autopilot.pump(20.0, until=lambda m: m.get_type() == "HEARTBEAT")
    for _ in range(20):
        old = Stamp(len(rig.written), time.monotonic_ns() - 400_000_000, time.time_ns() - 400_000_000)
        rig.ring.write(scene_frame(old.seq, old), old)
        rig.written.append(old)
        autopilot.pump(0.05)
    autopilot.pump(0.3)
    assert not of_type(autopilot.received, "OBSTACLE_DISTANCE")
    assert of_type(autopilot.received, "HEARTBEAT")[-1].system_status == mavlink.MAV_STATE_CRITICAL


def test_a_dropped_tcp_link_is_reopened_without_restarting_the_bridge() -> None:
    port = free_port(socket.SOCK_STREAM)
    autopilot = Autopilot(f"tcpin:127.0.0.1:{port}")
    rig = start_bridge(f"tcp:127.0.0.1:{port}")
    try:
        assert autopilot.pump(20.0, until=lambda m: m.get_type() == "HEARTBEAT")
        feed(rig, autopilot, 1.0)
        assert of_type(autopilot.received, "OBSTACLE_DISTANCE")
        pid = rig.process.pid
        autopilot.close()  # the cable is pulled
        for _ in range(30):
            rig.write()
            time.sleep(0.05)
        autopilot.received.clear()
        autopilot.open()  # and plugged back in
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline and not (of_type(autopilot.received, "OBSTACLE_DISTANCE")
                                                   and of_type(autopilot.received, "HEARTBEAT")):
            feed(rig, autopilot, 0.2)
        assert of_type(autopilot.received, "OBSTACLE_DISTANCE"), "the feed did not come back"
        assert of_type(autopilot.received, "HEARTBEAT")
        assert rig.process.is_alive() and rig.process.pid == pid
        health = read_health(rig.instance, ["mavlink"])["mavlink"]
        assert health["counters"]["links_opened"] >= 2 and health["counters"]["link_errors"] >= 1
    finally:
        stop_bridge(rig)
        autopilot.close()


def test_signed_link_reaches_a_peer_with_the_key_and_no_other(tmp_path: Path) -> None:
    key = bytes(range(32))
    key_file = tmp_path / "signing.key"
    key_file.write_text(key.hex() + "\n")
    key_file.chmod(0o600)
    port = free_port()
    autopilot = Autopilot(f"udpin:127.0.0.1:{port}", key=key)
    rig = start_bridge(f"udpout:127.0.0.1:{port}", f'signing_key_file = "{key_file}"')
    try:
        assert autopilot.pump(20.0, until=lambda m: m.get_type() == "HEARTBEAT"), "a signed heartbeat"
        feed(rig, autopilot, 1.0)
        obstacles = of_type(autopilot.received, "OBSTACLE_DISTANCE")
        assert obstacles and all(m._signed for m in obstacles)
        # the bridge accepted our signed TIMESYNC answers: time_usec is on our (offset) clock
        assert obstacles[-1].time_usec * 1000 > CLOCK_OFFSET_NS
        autopilot.close()
        autopilot.key = bytes(32)  # a peer with the wrong key gets nothing it can trust
        autopilot.open()
        autopilot.received.clear()
        feed(rig, autopilot, 0.5)
        assert not of_type(autopilot.received, "OBSTACLE_DISTANCE")
        assert of_type(autopilot.received, "BAD_DATA")
    finally:
        stop_bridge(rig)
        autopilot.close()


def test_a_key_file_others_can_read_keeps_the_bridge_down_and_says_chmod(tmp_path: Path) -> None:
    key_file = tmp_path / "signing.key"
    key_file.write_bytes(bytes(32))
    key_file.chmod(0o644)
    port = free_port()
    autopilot = Autopilot(f"udpin:127.0.0.1:{port}")
    rig = start_bridge(f"udpout:127.0.0.1:{port}", f'signing_key_file = "{key_file}"')
    try:
        deadline = time.monotonic() + 20.0
        health = None
        while time.monotonic() < deadline and (health is None or health["state"] != "failed"):
            time.sleep(0.1)
            health = read_health(rig.instance, ["mavlink"])["mavlink"]
        assert health is not None and health["state"] == "failed"
        assert "chmod 600" in health["reason"] and str(key_file) in health["reason"]
        rig.write()
        assert not autopilot.pump(0.5), "nothing is sent, unsigned or otherwise"
        assert rig.process.is_alive()  # down on purpose, not crash-looping
    finally:
        stop_bridge(rig)
        autopilot.close()

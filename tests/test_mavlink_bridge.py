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
from edge_runtime.mavlink.bridge import Bridge, settings_from_config
from edge_runtime.mavlink.link import LINK_TIMEOUT_S, mavlink, mavutil
from edge_runtime.mavlink.sectors import SectorLayout
from edge_runtime.interfaces.messages import FREE, OCCUPIED, Detection, DetectionsMsg, GridMsg, TimeStamp, encode_perception
from edge_runtime.runtime.health import HealthReporter, read_health
from edge_runtime.runtime.shm import LatestRing, ring_name, unlink_instance
from edge_runtime.runtime.stamps import Stamp
from edge_runtime.runtime.supervisor import child_main

HFOV, MAX_RANGE = 90.0, 40.0
LAYOUT = SectorLayout(hfov_deg=HFOV, sectors=72, min_distance_m=1.0, max_distance_m=MAX_RANGE)
OBSTACLE_RANGE, OBSTACLE_BEARING = 22.0, 17.0
CLOCK_OFFSET_NS = 7_000_000_000  # the fake autopilot's clock runs 7 s ahead of ours
STALE_MS = 300
pytestmark = pytest.mark.timeout(120)


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def scene_frame(seq: int, stamp: Stamp, degraded: tuple[str, ...] = (), range_m: float = OBSTACLE_RANGE) -> bytes:
    """Open water seen out to 50 m ahead and 30 m each side, with one buoy-sized obstacle (1 m
    across) at a known bearing and range, detected and ranged by radar."""
    cell, ahead, side = 0.5, 50.0, 30.0
    cells = np.full((round(ahead / cell), round(2 * side / cell)), FREE, np.uint8)
    b = math.radians(OBSTACLE_BEARING)
    x, y = range_m * math.cos(b), range_m * math.sin(b)
    xs, ys = np.meshgrid(np.arange(0.0, ahead, cell) + cell / 2, np.arange(-side, side, cell) + cell / 2, indexing="ij")
    cells[np.hypot(xs - x, ys - y) <= 0.5] = OCCUPIED
    time_stamp = TimeStamp(stamp.mono_ns, stamp.wall_ns)
    grid = GridMsg(seq, time_stamp, cell, 0.0, ahead, -side, side, cells)
    buoy = Detection(1, "buoy", 0.9, (600.0, 300.0, 640.0, 340.0), range_m, OBSTACLE_BEARING, -0.2, 3.0,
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
        f"min_distance_m = 1.0\nobstacle_3d = true\nstale_ms = {STALE_MS}\n{extra}", "test.toml")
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
        self.lat_deg = 52.0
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
                mav.global_position_int_send(1000, int(self.lat_deg * 1e7), int(4.0 * 1e7), 1500, 500, 100, 0, 0, 9000)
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

    # fresh again, but degraded: sent at once, and reported once it held for the hysteresis' 2 s
    feed(rig, autopilot, 3.0, degraded=("radar_lost",))
    resumed = [m for t, m in autopilot.received if m.get_type() == "OBSTACLE_DISTANCE" and t > sent_after[-1] + 1.0]
    assert resumed
    recent = autopilot.received[-40:]
    assert of_type(recent, "HEARTBEAT")[-1].system_status == mavlink.MAV_STATE_CRITICAL
    assert any("radar_lost" in m.text for m in of_type(autopilot.received, "STATUSTEXT"))


def test_never_sends_a_frame_that_arrives_already_stale(udp_rig: tuple[Rig, Autopilot]) -> None:
    rig, autopilot = udp_rig
    autopilot.pump(20.0, until=lambda m: m.get_type() == "HEARTBEAT")
    for _ in range(20):
        age_ns = (STALE_MS + 100) * 1_000_000
        old = Stamp(len(rig.written), time.monotonic_ns() - age_ns, time.time_ns() - age_ns)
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
        assert health.counters["links_opened"] >= 2 and health.counters["link_errors"] >= 1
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
        while time.monotonic() < deadline and (health is None or health.state != "failed"):
            time.sleep(0.1)
            health = read_health(rig.instance, ["mavlink"])["mavlink"]
        assert health is not None and health.state == "failed"
        assert "chmod 600" in health.reason and str(key_file) in health.reason
        rig.write()
        assert not autopilot.pump(0.5), "nothing is sent, unsigned or otherwise"
        assert rig.process.is_alive()  # down on purpose, not crash-looping
    finally:
        stop_bridge(rig)
        autopilot.close()


def forged(encode, key: bytes, timestamp: int, system: int = 1, component: int = 1) -> bytes:
    """One message from ``system``/``component`` on link 0, signed with ``key`` at ``timestamp``;
    ``encode(mav)`` makes it."""
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    if key:
        mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.timestamp = key, True, timestamp
    return encode(mav).pack(mav)


def boat_heartbeat(mav):
    return mav.heartbeat_encode(mavlink.MAV_TYPE_SURFACE_BOAT, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                mavlink.MAV_STATE_ACTIVE)


def wait_for_pose(rig: Rig, autopilot: Autopilot, lat_deg: float, seconds: float = 10.0) -> bool:
    with VesselPoseReader(rig.instance) as reader:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            rig.write()
            autopilot.pump(0.1)
            pose = reader.latest()
            if pose is not None and pose.lat_deg == pytest.approx(lat_deg):
                return True
    return False


def test_one_forged_packet_with_the_last_timestamp_does_not_switch_signing_off(tmp_path: Path) -> None:
    key = bytes(range(32))
    key_file = tmp_path / "signing.key"
    key_file.write_bytes(key)
    key_file.chmod(0o600)
    port = free_port()
    autopilot = Autopilot(f"udpin:127.0.0.1:{port}", key=key)
    rig = start_bridge(f"udpout:127.0.0.1:{port}", f'signing_key_file = "{key_file}"')
    try:
        assert autopilot.pump(20.0, until=lambda m: m.get_type() == "HEARTBEAT")
        assert wait_for_pose(rig, autopilot, 52.0), "the signed autopilot's pose arrives"
        # the attack: the autopilot's stream (link 0, system 1, component 1), a bad signature, timestamp 2^48-1
        autopilot.link.write(forged(boat_heartbeat, bytes(32), 2**48 - 1))
        autopilot.lat_deg = 53.0
        assert wait_for_pose(rig, autopilot, 53.0), "genuine signed packets are still accepted after the attack"
        autopilot.received.clear()
        feed(rig, autopilot, 0.5)
        assert of_type(autopilot.received, "OBSTACLE_DISTANCE"), "and the feed runs on"
        health = read_health(rig.instance, ["mavlink"])["mavlink"]
        assert health.counters["signature_rejected"] >= 1 and health.counters["signature_bad"] >= 1
        assert health.state == "ok", health.reason
    finally:
        stop_bridge(rig)
        autopilot.close()


def test_only_the_configured_autopilot_moves_the_pose(udp_rig: tuple[Rig, Autopilot]) -> None:
    rig, autopilot = udp_rig
    autopilot.pump(20.0, until=lambda m: m.get_type() == "HEARTBEAT")
    assert wait_for_pose(rig, autopilot, 52.0)
    spoof_position = lambda mav: mav.global_position_int_encode(  # noqa: E731
        1000, int(10.0 * 1e7), int(4.0 * 1e7), 1500, 500, 100, 0, 0, 9000)
    with VesselPoseReader(rig.instance) as reader:
        lats = set()
        for _ in range(30):  # a second autopilot (system 77) on the link, claiming lat 10
            autopilot.link.write(forged(boat_heartbeat, b"", 0, system=77))
            autopilot.link.write(forged(spoof_position, b"", 0, system=77))
            rig.write()
            autopilot.pump(0.05)
            pose = reader.latest()
            lats.add(pose.lat_deg if pose is not None else None)
    assert lats == {52.0}, lats
    health = read_health(rig.instance, ["mavlink"])["mavlink"]
    assert health.counters["other_autopilot_heartbeats"] >= 10
    assert health.state == "degraded" and "another autopilot appeared (system 77 component 1)" in health.reason
    assert health.extra["autopilot"] == "system 1 component 1: heard"
    assert health.extra["other_autopilots"] == ["system 77 component 1"]
    asked = {m.target_system for m in of_type(autopilot.received, "COMMAND_LONG")}
    assert asked == {1}, "pose streams are asked of the configured autopilot only"


def test_latency_at_the_bound_is_one_steady_stale_and_no_stale_frame_is_sent(udp_rig: tuple[Rig, Autopilot]) -> None:
    """Perception that alternates fresh and stale frames (its latency at the bound): every fresh one
    is sent, no stale one, and the autopilot hears one "feed stopped" and a steady CRITICAL, at 1 Hz."""
    rig, autopilot = udp_rig
    autopilot.pump(20.0, until=lambda m: m.get_type() == "HEARTBEAT")
    feed(rig, autopilot, 1.0)
    autopilot.received.clear()
    stale_range, stale_age_ns = 30.0, (STALE_MS + 300) * 1_000_000
    start = time.monotonic()
    for i in range(40):  # 4 s at 10 frames/s, every other frame already stale when it lands
        stamp = Stamp.now(len(rig.written))
        if i % 2:
            stamp = Stamp(stamp.seq, stamp.mono_ns - stale_age_ns, stamp.wall_ns - stale_age_ns)
        rig.ring.write(scene_frame(stamp.seq, stamp, range_m=stale_range if i % 2 else OBSTACLE_RANGE), stamp)
        rig.written.append(stamp)
        autopilot.pump(0.1)
    window_s = time.monotonic() - start
    got = autopilot.received
    nearest = [min(m.distances) / 100.0 for m in of_type(got, "OBSTACLE_DISTANCE")]
    assert nearest and all(abs(d - OBSTACLE_RANGE) < 1.0 for d in nearest), "only fresh frames go out"
    texts = [m.text for m in of_type(got, "STATUSTEXT")]
    assert len(texts) == 1 and "feed stopped" in texts[0], texts
    beats = of_type(got, "HEARTBEAT")
    assert len(beats) <= window_s / 0.5 + 1, f"{len(beats)} HEARTBEATs in {window_s:.1f} s"
    assert all(b.system_status == mavlink.MAV_STATE_CRITICAL for b in beats[1:])
    health = read_health(rig.instance, ["mavlink"])["mavlink"]
    assert health.counters["feed_stops"] == 1 and health.counters["stale_crossings"] >= 5
    feed(rig, autopilot, 3.0)  # fresh again for longer than the 2 s hold
    assert "perception ok" in of_type(autopilot.received, "STATUSTEXT")[-1].text
    assert of_type(autopilot.received, "HEARTBEAT")[-1].system_status == mavlink.MAV_STATE_ACTIVE


def test_a_long_statustext_arrives_whole_in_mavlink2_chunks(udp_rig: tuple[Rig, Autopilot]) -> None:
    rig, autopilot = udp_rig
    autopilot.pump(20.0, until=lambda m: m.get_type() == "HEARTBEAT")
    flags = ("camera_lost", "radar_lost", "perception_over_budget", "grid_partial")
    feed(rig, autopilot, 1.0, degraded=flags)
    texts = of_type(autopilot.received, "STATUSTEXT")
    assert all(len(m.text) <= 50 for m in texts)
    assert all(m.id == 0 and m.chunk_seq == 0 for m in texts if len(m.text) < 50 and m.id == 0)
    chunks = [m for m in texts if m.id != 0]
    assert chunks and len({m.id for m in chunks}) == 1
    assert [m.chunk_seq for m in chunks] == list(range(len(chunks)))
    assert "".join(m.text for m in chunks) == "usv-edge: degraded: " + ", ".join(flags)


def test_no_autopilot_or_only_bad_signatures_is_degraded_with_a_count_and_few_log_lines(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """The bridge in this process (for its log): first nobody answers, then a peer with the wrong
    key floods it with signed heartbeats."""
    key_file = tmp_path / "signing.key"
    key_file.write_bytes(bytes(range(32)))
    key_file.chmod(0o600)
    port = free_port()
    peer = Autopilot(f"udpin:127.0.0.1:{port}", key=bytes(32))
    config = config_from_toml(f'[mavlink]\nurl = "udpout:127.0.0.1:{port}"\nsigning_key_file = "{key_file}"\n')
    instance = f"t{os.getpid()}_{uuid.uuid4().hex[:8]}"
    health = HealthReporter(instance, "mavlink")
    bridge = Bridge(settings_from_config(config), instance, health)
    caplog.set_level(logging.INFO)

    def run(seconds: float, flood: bool = False) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            bridge.step()
            if not flood:
                continue  # nobody answers
            if peer.received:  # the peer knows the bridge's address once it heard from it
                for _ in range(20):
                    peer.link.mav.heartbeat_send(mavlink.MAV_TYPE_SURFACE_BOAT, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                 0, 0, mavlink.MAV_STATE_ACTIVE)
            peer.pump(0.005)

    try:
        run(LINK_TIMEOUT_S + 0.5)
        assert health.state == "degraded" and health.reason.endswith("autopilot system 1 component 1 not heard")
        run(2.0, flood=True)
        assert health.state == "degraded", health.reason
        assert "autopilot system 1 component 1 not heard: packets arrive but fail the signature check" in health.reason
        assert health.counters["signature_rejected"] >= 100 and health.counters["signature_bad"] >= 100
        lines = [r.getMessage() for r in caplog.records]
        assert not [line for line in lines if "sig mismatch" in line], "pymavlink's per-packet lines stay out"
        assert len([line for line in lines if "signature" in line]) <= 2, lines
    finally:
        bridge.close()
        health.close()
        peer.close()
        unlink_instance(instance)

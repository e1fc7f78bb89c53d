"""Radar sources: TI mmWave UART TLV, Continental ARS548 UDP, WaterScenes CSV replay.

Corrupt input of every kind (garbage, truncation, wrong magic, lying lengths, NaN fields) must be
counted and skipped without losing the good packets around it; real sockets, a real pty and
pyserial's loop:// carry the bytes.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import os
import re
import select
import socket
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from edge_runtime.drivers import ars548
from edge_runtime.drivers.ars548 import Ars548Udp, encode_ars548_detections, parse_datagram
from edge_runtime.drivers.base import SourceError
from edge_runtime.drivers.radar_csv import RadarCsvReplay
from edge_runtime.drivers.ti_mmwave import MAGIC, TiMmwaveSerial, TlvStreamParser, encode_ti_frame
from edge_runtime.waterscenes.formats import write_radar_csv
from edge_runtime.waterscenes.schema import RADAR_COLUMNS, RadarPoints


def random_points(rng: np.random.Generator, n: int) -> RadarPoints:
    """Points in front of the radar in the WaterScenes frame (X right, Y down, Z forward)."""
    return RadarPoints.from_columns(
        x=rng.uniform(-20, 20, n), y=rng.uniform(-3, 1, n), z=rng.uniform(2, 120, n),
        doppler=rng.uniform(-8, 8, n), power=rng.integers(0, 40, n).astype(float),
    )


# --- TI mmWave -------------------------------------------------------------------------------


def test_ti_round_trip_keeps_every_point() -> None:
    points = random_points(np.random.default_rng(1), 40)
    parser = TlvStreamParser()
    frames = parser.feed(encode_ti_frame(points, frame_number=7))
    assert len(frames) == 1 and frames[0].frame_number == 7
    out = frames[0].to_radar_points(timestamp=1700000000.5)
    assert out.columns[: len(RADAR_COLUMNS)] == RADAR_COLUMNS
    for name in ("x", "y", "z", "doppler"):
        np.testing.assert_allclose(out[name], points[name], atol=1e-4)
    np.testing.assert_allclose(out["power"], points["power"], atol=0.051)
    xyz = np.column_stack([points["x"], points["y"], points["z"]])
    np.testing.assert_allclose(out["range"], np.linalg.norm(xyz, axis=1), atol=1e-4)
    assert np.isnan(out["u"]).all() and (out["label"] == -1).all() and (out["timestamp"] == 1700000000.5).all()
    assert parser.counters == {"frames": 1, "bad_packets": 0, "unsupported_packets": 0, "garbage_bytes": 0,
                               "bad_points": 0}


def hand_built_ti_packet(points: list[tuple[float, float, float, float]], snr_tenths: list[int] | None,
                         num_detected: int | None = None, total_extra: int = 0, frame_number: int = 0) -> bytes:
    """A packet written straight from the TI documentation, independent of encode_ti_frame."""
    tlvs = b""
    point_bytes = b"".join(struct.pack("<4f", *p) for p in points)
    tlvs += struct.pack("<2I", 1, len(point_bytes)) + point_bytes
    num_tlvs = 1
    if snr_tenths is not None:
        side = b"".join(struct.pack("<2h", s, 50) for s in snr_tenths)
        tlvs += struct.pack("<2I", 7, len(side)) + side
        num_tlvs += 1
    total = 40 + len(tlvs)
    total += (-total) % 32
    n = len(points) if num_detected is None else num_detected
    header = MAGIC + struct.pack("<8I", 0x03060004, total + total_extra, 0xA6843, frame_number, 0, n, num_tlvs, 0)
    return (header + tlvs).ljust(total, b"\0")


def test_ti_axes_become_waterscenes_axes() -> None:
    """TI x right, y forward, z up -> WaterScenes X right, Y down, Z forward."""
    frame = TlvStreamParser().feed(hand_built_ti_packet([(1.0, 10.0, 2.0, -3.0)], [123]))[0]
    out = frame.to_radar_points(0.0)
    assert (out["x"][0], out["y"][0], out["z"][0]) == (1.0, -2.0, 10.0)
    assert out["azimuth"][0] == pytest.approx(math.degrees(math.atan2(1, 10)))  # right is positive
    assert out["elevation"][0] == pytest.approx(math.degrees(math.atan2(2, math.hypot(1, 10))))  # up is positive
    assert out["doppler"][0] == -3.0 and out["power"][0] == pytest.approx(12.3)


def test_ti_any_chunking_gives_the_same_frames() -> None:
    rng = np.random.default_rng(2)
    stream = b"".join(encode_ti_frame(random_points(rng, 5 + i), frame_number=i) for i in range(6))
    parser = TlvStreamParser()
    frames = []
    at = 0
    while at < len(stream):
        size = int(rng.integers(1, 50))
        frames += parser.feed(stream[at : at + size])
        at += size
    assert [f.frame_number for f in frames] == list(range(6))
    assert [len(f.xyz) for f in frames] == [5 + i for i in range(6)]


def test_ti_garbage_between_packets_is_counted_and_skipped() -> None:
    rng = np.random.default_rng(3)
    garbage = [bytes(rng.integers(0, 256, int(k), dtype=np.uint8)) for k in (13, 200, 1)]
    assert not any(MAGIC in g for g in garbage)
    packets = [encode_ti_frame(random_points(rng, 3), frame_number=i) for i in range(3)]
    stream = garbage[0] + packets[0] + garbage[1] + packets[1] + garbage[2] + packets[2] + b"\x02\x01\x04"
    parser = TlvStreamParser()
    assert [f.frame_number for f in parser.feed(stream)] == [0, 1, 2]
    assert parser.counters["garbage_bytes"] == 13 + 200 + 1
    assert parser.counters["bad_packets"] == 0


def test_ti_wrong_magic_loses_only_that_packet() -> None:
    first = bytearray(encode_ti_frame(random_points(np.random.default_rng(4), 4), frame_number=1))
    first[3] ^= 0xFF
    second = encode_ti_frame(random_points(np.random.default_rng(5), 4), frame_number=2)
    parser = TlvStreamParser()
    assert [f.frame_number for f in parser.feed(bytes(first) + second)] == [2]
    assert parser.counters["garbage_bytes"] == len(first)


@pytest.mark.parametrize(
    ("corrupt", "reason"),
    [
        (lambda p: hand_built_ti_packet(p, [1, 2], total_extra=1024), "the length lies"),
        (lambda p: hand_built_ti_packet(p, [1, 2], total_extra=-40), "past the packet end"),
        (lambda p: hand_built_ti_packet(p, [1, 2], num_detected=3), "needs 48"),
        (lambda p: hand_built_ti_packet(p, [1, 2], total_extra=(1 << 21)), "over the 1048576-byte limit"),
        (lambda p: hand_built_ti_packet(p, [1, 2])[:70], "truncated"),
    ],
    ids=["length-too-long", "length-too-short", "point-count-mismatch", "oversized", "truncated"],
)
def test_ti_lying_lengths_are_rejected_and_the_next_packet_survives(corrupt, reason, caplog) -> None:
    good_points = [(1.0, 5.0, 0.5, 0.0), (-2.0, 8.0, 1.0, 1.0)]
    bad = corrupt(good_points)
    good = hand_built_ti_packet(good_points, [1, 2], frame_number=9)
    parser = TlvStreamParser()
    frames = parser.feed(bad + good)
    assert [f.frame_number for f in frames] == [9]
    assert parser.counters["bad_packets"] == 1
    message = next(r.getMessage() for r in caplog.records if "skipped" in r.getMessage())
    assert reason in message and re.search(r"byte \d+", message)


def test_ti_nan_and_impossible_points_are_dropped_and_counted() -> None:
    packet = hand_built_ti_packet([(float("nan"), 5.0, 0.0, 0.0), (1.0, 5.0, 0.0, 0.0), (0.0, 7.0, 0.0, float("inf")),
                                   (0.0, 3.0e7, 0.0, 0.0), (0.0, 9.0, 0.0, 0.0)], [10, 20, 30, 40, 50])
    parser = TlvStreamParser()
    frame = parser.feed(packet)[0]
    assert frame.xyz[:, 1].tolist() == [5.0, 9.0] and frame.snr_db.tolist() == [2.0, 5.0]
    assert parser.counters["bad_points"] == 3


def test_ti_points_without_a_point_tlv_is_rejected_not_an_empty_sea() -> None:
    header = MAGIC + struct.pack("<8I", 0x03060004, 64, 0xA6843, 0, 0, 5, 0, 0)
    parser = TlvStreamParser()
    assert parser.feed(header.ljust(64, b"\0")) == []
    assert parser.counters["bad_packets"] == 1


def test_ti_side_info_optional_and_unknown_tlvs_skipped() -> None:
    points = random_points(np.random.default_rng(6), 3)
    points.data[:, RADAR_COLUMNS.index("power")] = np.nan
    frame = TlvStreamParser().feed(encode_ti_frame(points, extra_tlvs=[(2, bytes(256)), (9, bytes(40))]))[0]
    assert frame.snr_db is None
    assert np.isnan(frame.to_radar_points(0.0)["power"]).all()


def test_ti_fuzzed_stream_never_raises_and_keeps_every_intact_packet() -> None:
    rng = np.random.default_rng(7)
    stream, intact = b"", []
    for i in range(40):
        packet = bytearray(encode_ti_frame(random_points(rng, int(rng.integers(0, 20))), frame_number=i))
        action = rng.integers(0, 4)
        if action == 0:  # flip bytes anywhere, header included
            for at in rng.integers(0, len(packet), 3):
                packet[at] ^= int(rng.integers(1, 256))
        elif action == 1:  # cut short
            packet = packet[: int(rng.integers(1, len(packet)))]
        else:
            intact.append(i)
        stream += bytes(packet) + bytes(rng.integers(0, 256, int(rng.integers(0, 30)), dtype=np.uint8))
    parser = TlvStreamParser()
    frames = []
    for at in range(0, len(stream), 97):
        frames += parser.feed(stream[at : at + 97])
    assert set(intact) <= {f.frame_number for f in frames}


def test_ti_serial_loopback_delivers_frames() -> None:
    source = TiMmwaveSerial("loop://", silence_timeout_s=5.0)
    source.open()
    try:
        points = random_points(np.random.default_rng(8), 12)
        source.serial.write(b"noise" + encode_ti_frame(points, frame_number=1)
                            + encode_ti_frame(points, frame_number=2))
        readings = []
        deadline = time.monotonic() + 3.0
        while len(readings) < 2 and time.monotonic() < deadline:
            readings += source.read(0.5)
        assert [r.kind for r in readings] == ["radar", "radar"]
        assert all(len(r.data) == 12 and r.capture_mono_ns <= time.monotonic_ns() for r in readings)
        np.testing.assert_allclose(readings[1].data["z"], points["z"], atol=1e-4)
        assert source.counters["frames"] == 2 and source.counters["garbage_bytes"] == 5
    finally:
        source.close()


def test_ti_serial_silence_is_a_lost_sensor() -> None:
    source = TiMmwaveSerial("loop://", silence_timeout_s=0.3)
    source.open()
    try:
        assert source.read(0.1) == []
        time.sleep(0.3)
        with pytest.raises(SourceError, match="no valid frame from TI mmWave on loop://"):
            source.read(0.1)
    finally:
        source.close()


def test_ti_serial_missing_port_names_it() -> None:
    with pytest.raises(SourceError, match="/dev/ttyUSB-not-here"):
        TiMmwaveSerial("/dev/ttyUSB-not-here").open()


def test_ti_socket_stream_then_disconnect_is_lost() -> None:
    """A serial-to-network bridge (socket://): frames across TCP segments, then the peer goes away."""
    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]
    packets = b"".join(encode_ti_frame(random_points(np.random.default_rng(9), 4), frame_number=i) for i in range(3))

    def serve() -> None:
        conn, _ = server.accept()
        with conn:
            conn.recv(2)  # pyserial flushes what arrives while socket:// opens: send once the client is ready
            for at in range(0, len(packets), 100):
                conn.sendall(packets[at : at + 100])
                time.sleep(0.01)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    source = TiMmwaveSerial(f"socket://127.0.0.1:{port}", silence_timeout_s=5.0)
    source.open()
    try:
        source.serial.write(b"go")
        frames = []
        with pytest.raises(SourceError, match="lost"):
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                frames += source.read(0.2)
        assert len(frames) == 3 and source.counters["garbage_bytes"] == 0
    finally:
        source.close()
        server.close()
        thread.join(2)


class FakeTiCli:
    """The demo's CLI on a real pty: answers Done (or an error for one command) and a prompt."""

    def __init__(self, refuse: str | None = None) -> None:
        self.master, slave = os.openpty()
        self.path = os.ttyname(slave)
        self._slave = slave
        self.refuse = refuse
        self.commands: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        pending = b""
        while not self._stop.is_set():
            if not select.select([self.master], [], [], 0.05)[0]:
                continue
            pending += os.read(self.master, 1024)
            while b"\n" in pending:
                line, pending = pending.split(b"\n", 1)
                command = line.decode().strip()
                self.commands.append(command)
                answer = "Error -1" if command.split()[0] == self.refuse else "Done"
                os.write(self.master, f"{command}\r\n{answer}\r\nmmwDemo:/>".encode())

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        os.close(self.master)
        os.close(self._slave)


def test_ti_cli_configuration_is_sent_line_by_line(tmp_path: Path) -> None:
    cfg = tmp_path / "profile.cfg"
    cfg.write_text("% exported by mmWave visualizer\nsensorStop\nflushCfg\n\nchannelCfg 15 7 0\n"
                   "  % indented comment\nsensorStart\n")
    cli = FakeTiCli()
    try:
        source = TiMmwaveSerial("loop://", config_port=cli.path, config_file=str(cfg))
        source.open()
        source.close()
        assert cli.commands == ["sensorStop", "flushCfg", "channelCfg 15 7 0", "sensorStart"]
    finally:
        cli.close()


def test_ti_cli_refusal_names_the_file_line(tmp_path: Path) -> None:
    cfg = tmp_path / "profile.cfg"
    cfg.write_text("sensorStop\nprofileCfg 0 60 bad\nsensorStart\n")
    cli = FakeTiCli(refuse="profileCfg")
    try:
        with pytest.raises(SourceError, match=r"profile\.cfg:2: the radar refused `profileCfg 0 60 bad`.*Error -1"):
            TiMmwaveSerial("loop://", config_port=cli.path, config_file=str(cfg)).open()
        assert "sensorStart" not in cli.commands
    finally:
        cli.close()


def test_ti_cli_configuration_without_sensor_start_is_refused(tmp_path: Path) -> None:
    cfg = tmp_path / "profile.cfg"
    cfg.write_text("sensorStop\nflushCfg\n")
    with pytest.raises(SourceError, match="no sensorStart line"):
        TiMmwaveSerial("loop://", config_port="loop://", config_file=str(cfg)).open()


# --- Continental ARS548 ------------------------------------------------------------------------


def documented_rows(table_heading: str) -> list[tuple[int, str, str]]:
    """(offset, field, type) rows of one table in the ars548 module docstring."""
    text = ars548.__doc__.split(table_heading, 1)[1].split("\n\n", 2)[1]
    rows = re.findall(r"^\| \+?(\d+) \| (\w+) \| (\w+) ", text, re.M)
    return [(int(offset), name, kind) for offset, name, kind in rows]


def test_ars548_docstring_layout_matches_the_code_table() -> None:
    header_rows = documented_rows("Datagram (big-endian")
    detection_rows = documented_rows("Detection record")
    assert len(detection_rows) == len(ars548.DETECTION_LAYOUT)
    for offset, name, kind in header_rows:
        if name == "detections":
            assert offset == ars548.DETECTIONS_OFFSET
        elif name == "reserved":
            assert offset == ars548.DATAGRAM_BYTES - ars548.RESERVED_BYTES
        else:
            assert ars548.field_offset(name) == offset, name
            assert dict(ars548.HEADER_LAYOUT + ars548.TRAILER_LAYOUT)[name] == kind, name
    for offset, name, kind in detection_rows:
        assert ars548.DETECTION_DTYPE.fields[name][1] == offset, name
        assert dict(ars548.DETECTION_LAYOUT)[name] == kind, name
    assert ars548.TRAILER_OFFSET + ars548.TRAILER_DTYPE.itemsize + ars548.RESERVED_BYTES == 35336


def test_ars548_round_trip() -> None:
    points = random_points(np.random.default_rng(10), 60)
    datagram = encode_ars548_detections(points, sensor_time_ns=12_500_000_000, sequence=42)
    assert len(datagram) == 35336
    detections = parse_datagram(datagram)
    assert detections.sensor_time_ns == 12_500_000_000 and detections.sequence == 42
    out = detections.to_radar_points(timestamp=5.0)
    for name in ("x", "y", "z"):
        np.testing.assert_allclose(out[name], points[name], atol=2e-4 * 120)
    np.testing.assert_allclose(out["doppler"], points["doppler"], atol=1e-5)
    np.testing.assert_allclose(out["power"], points["power"])


def hand_built_ars548(detections: list[dict[str, float]], num: int | None = None) -> bytearray:
    """A datagram written at the documented offsets, independent of the encoder."""
    data = bytearray(35336)
    struct.pack_into(">HHI", data, 0, 0, 336, 35328)
    for i, d in enumerate(detections):
        at = 101 + 44 * i
        struct.pack_into(">f", data, at + 0, d["az"])
        struct.pack_into(">B", data, at + 8, int(d.get("flags", 0)))
        struct.pack_into(">f", data, at + 9, d["el"])
        struct.pack_into(">f", data, at + 17, d["range"])
        struct.pack_into(">f", data, at + 25, d["rate"])
        struct.pack_into(">b", data, at + 33, int(d["rcs"]))
    struct.pack_into(">I", data, 35309, len(detections) if num is None else num)
    return data


def test_ars548_axes_become_waterscenes_axes() -> None:
    """Sensor azimuth positive to the left (ISO 8855) -> WaterScenes azimuth positive to the right."""
    data = hand_built_ars548([{"az": 0.1, "el": 0.05, "range": 20.0, "rate": 1.5, "rcs": -7}])
    out = parse_datagram(bytes(data)).to_radar_points(0.0)
    assert out["x"][0] == pytest.approx(-20 * math.cos(0.05) * math.sin(0.1), abs=1e-5)
    assert out["y"][0] == pytest.approx(-20 * math.sin(0.05), abs=1e-5)
    assert out["z"][0] == pytest.approx(20 * math.cos(0.05) * math.cos(0.1), abs=1e-5)
    assert out["azimuth"][0] == pytest.approx(-math.degrees(0.1), abs=1e-4)
    assert out["elevation"][0] == pytest.approx(math.degrees(0.05), abs=1e-4)
    assert out["range"][0] == pytest.approx(20.0, abs=1e-5)
    assert (out["doppler"][0], out["power"][0]) == (1.5, -7.0)


@pytest.mark.parametrize(
    ("datagram", "message"),
    [
        (b"\x00\x00\x01", "3-byte datagram, shorter than the 8-byte header"),
        (bytes(hand_built_ars548([]))[:20000], "PayloadLength at byte 4 says 35328 but 19992"),
        (struct.pack(">HHI", 0, 336, 100) + bytes(35328), "PayloadLength at byte 4 says 100"),
        (struct.pack(">HHI", 0, 336, 35330) + bytes(35330), "DetectionList of 35338 bytes"),
        (struct.pack(">HHI", 0, 999, 0), "MethodID at byte 2 is 999"),
        (bytes(hand_built_ars548([], num=801)), "List_NumOfDetections at byte 35309 is 801"),
    ],
    ids=["short", "truncated", "length-lies", "oversized", "unknown-method", "too-many-detections"],
)
def test_ars548_bad_datagrams_name_the_byte(datagram: bytes, message: str) -> None:
    with pytest.raises(ars548.PacketError, match=re.escape(message)):
        parse_datagram(datagram)


def test_ars548_other_messages_are_ignored() -> None:
    assert parse_datagram(struct.pack(">HHI", 0, 380, 61) + bytes(61)) is None
    assert parse_datagram(struct.pack(">HHI", 0, 329, 9393) + bytes(9393)) is None


def test_ars548_nan_and_flagged_detections_are_skipped() -> None:
    good = {"az": 0.0, "el": 0.0, "range": 10.0, "rate": 0.0, "rcs": 1}
    data = hand_built_ars548([good, {**good, "range": float("nan")}, {**good, "flags": 4},
                              {**good, "rate": float("inf")}, {**good, "range": 0.0}, {**good, "range": 2.0e6},
                              {**good, "az": 7.0}, {**good, "range": 12.0}])
    detections = parse_datagram(bytes(data))
    assert detections.range_m.tolist() == [10.0, 12.0]
    assert (detections.invalid_detections, detections.bad_detections) == (1, 5)


def send_udp(address: tuple[str, int], datagrams: list[bytes]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        for datagram in datagrams:
            sender.sendto(datagram, address)


def read_frames(source, want: int, within_s: float = 3.0) -> list:
    readings = []
    deadline = time.monotonic() + within_s
    while len(readings) < want and time.monotonic() < deadline:
        readings += source.read(0.2)
    return readings


def test_ars548_udp_counts_bad_datagrams_and_delivers_good_ones() -> None:
    source = Ars548Udp(address="127.0.0.1", port=0, silence_timeout_s=0.5)
    source.open()
    try:
        points = random_points(np.random.default_rng(11), 30)
        good = encode_ars548_detections(points, sequence=1)
        send_udp(source.local_address, [
            b"garbage", good[:1000], good, struct.pack(">HHI", 0, 380, 4) + bytes(4), good,
        ])
        readings = read_frames(source, 2)
        assert len(readings) == 2 and all(r.kind == "radar" and len(r.data) == 30 for r in readings)
        np.testing.assert_allclose(readings[0].data["z"], points["z"], atol=0.03)
        assert source.counters["datagrams"] == 5
        counters = source.counters
        assert (counters["bad_datagrams"], counters["ignored_messages"], counters["frames"]) == (2, 1, 2)
        time.sleep(0.6)
        with pytest.raises(SourceError, match="no valid frame from ARS548 on 127.0.0.1"):
            source.read(0.05)
    finally:
        source.close()


def test_ars548_udp_keeps_std_flagged_detections_and_rate_limits_its_warnings(caplog) -> None:
    """Per datagram, 20 times a second: every bad one counted, the log one line per window with the
    count of the rest; a detection whose only flag is an invalid STD is delivered."""
    source = Ars548Udp(address="127.0.0.1", port=0, silence_timeout_s=5.0)
    source.open()
    try:
        points = random_points(np.random.default_rng(14), 3)
        flagged = encode_ars548_detections(points, invalid_flags=np.array([0x20, 0x01, 0x80]))
        with caplog.at_level(logging.WARNING, logger="edge_runtime.drivers.ars548"):
            send_udp(source.local_address, [b"garbage"] * 30 + [flagged])
            readings = read_frames(source, 1)
        assert [len(r.data) for r in readings] == [2]
        counters = source.counters
        assert (counters["bad_datagrams"], counters["invalid_detections"], counters["std_invalid_detections"]) == (
            30, 1, 2)
        lines = [r.getMessage() for r in caplog.records]
        assert len(lines) == 1 and "8-byte header" in lines[0]
    finally:
        source.close()


def test_ti_bad_packets_are_counted_each_and_logged_once_per_window(caplog) -> None:
    bad = hand_built_ti_packet([(1.0, 5.0, 0.5, 0.0)], [1], total_extra=1024)
    good = hand_built_ti_packet([(1.0, 5.0, 0.5, 0.0)], [1], frame_number=3)
    parser = TlvStreamParser()
    with caplog.at_level(logging.WARNING, logger="edge_runtime.drivers.ti_mmwave"):
        frames = parser.feed(bad * 25 + good)
    assert [f.frame_number for f in frames] == [3] and parser.counters["bad_packets"] == 25
    assert len([r for r in caplog.records if "skipped" in r.getMessage()]) == 1


def test_ars548_port_in_use_and_bad_group_are_reported() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        with pytest.raises(SourceError, match=f"cannot listen for ARS548 on 127.0.0.1:{port}"):
            Ars548Udp(address="127.0.0.1", port=port).open()
    with pytest.raises(SourceError, match="'radar.local' is not an IPv4 address"):
        Ars548Udp(address="radar.local").open()


def loopback_multicast_works(group: str) -> bool:
    """Whether this machine delivers multicast on the loopback interface at all (containers may not)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.bind((group, 0))
            membership = socket.inet_aton(group) + socket.inet_aton("127.0.0.1")
            probe.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
        except OSError:
            return False
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
            sender.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
            sender.sendto(b"probe", (group, probe.getsockname()[1]))
        return bool(select.select([probe], [], [], 0.5)[0])


@pytest.mark.parametrize(("interface", "sensor_address", "why"), [
    ("lo", "", "lo (127.0.0.1), as configured"),
    ("127.0.0.1", "", "lo (127.0.0.1), as configured"),
    ("", "127.0.0.9", "lo (127.0.0.1), the interface on the radar's subnet 127.0.0.0/8 (sensor_address 127.0.0.9)"),
], ids=["by-name", "by-address", "by-sensor-subnet"])
def test_ars548_multicast_group_on_loopback(interface: str, sensor_address: str, why: str, caplog) -> None:
    """The group is joined on the named interface (or the one on the radar's subnet) and the start
    log says which; a datagram sent to the group on lo arrives where this machine delivers multicast
    on the loopback interface at all (containers may not)."""
    group = "224.0.2.2"
    source = Ars548Udp(address=group, port=0, interface=interface, sensor_address=sensor_address)
    with caplog.at_level(logging.INFO, logger="edge_runtime.drivers.ars548"):
        source.open()
    try:
        assert source.joined.address == "127.0.0.1"
        assert f"ARS548: joined multicast group 224.0.2.2:{source.local_address[1]} on {why}" in caplog.text
        if not loopback_multicast_works(group):
            pytest.skip("joined and logged; this machine does not deliver multicast on the loopback interface")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
            sender.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
            datagram = encode_ars548_detections(random_points(np.random.default_rng(12), 5))
            sender.sendto(datagram, (group, source.local_address[1]))
        assert len(read_frames(source, 1)) == 1
    finally:
        source.close()


LOCAL = {"lo": ipaddress.IPv4Interface("127.0.0.1/8"), "eth0": ipaddress.IPv4Interface("192.168.1.20/24"),
         "eth1": ipaddress.IPv4Interface("10.13.1.166/24")}


@pytest.mark.parametrize(("interface", "sensor_address", "address", "why"), [
    ("", "10.13.1.113", "10.13.1.166", "eth1 (10.13.1.166), the interface on the radar's subnet 10.13.1.0/24"),
    ("eth0", "10.13.1.113", "192.168.1.20", "eth0 (192.168.1.20), as configured"),
    ("10.13.1.166", "", "10.13.1.166", "eth1 (10.13.1.166), as configured"),
    ("0.0.0.0", "10.13.1.113", "0.0.0.0", "0.0.0.0 as configured: the kernel picks"),
    ("", "172.16.0.5", "0.0.0.0", "0.0.0.0: no interface is on the subnet of sensor_address 172.16.0.5 "
                                  "(lo 127.0.0.1/8, eth0 192.168.1.20/24, eth1 10.13.1.166/24), so the kernel picks"),
    ("", "", "0.0.0.0", "0.0.0.0: neither interface nor sensor_address is set"),
], ids=["radar-subnet", "by-name", "by-address", "explicit-any", "no-subnet-match", "nothing-known"])
def test_ars548_interface_is_the_one_facing_the_radar(interface, sensor_address, address, why) -> None:
    """On a vessel with several network cards: the card on the radar's subnet, not the default route's."""
    join = ars548.resolve_interface(interface, sensor_address, LOCAL)
    assert join.address == address and join.why.startswith(why)
    assert join.guessed == (address == "0.0.0.0" and interface != "0.0.0.0")


@pytest.mark.parametrize(("interface", "sensor_address", "message"), [
    ("eth7", "", "ARS548 interface 'eth7' is neither the name nor the IPv4 address of an interface of this machine "
                 "(lo 127.0.0.1/8, eth0 192.168.1.20/24, eth1 10.13.1.166/24)"),
    ("10.9.9.9", "", "ARS548 interface '10.9.9.9' is neither"),
    ("", "radar.local", "ARS548 sensor_address 'radar.local' is not an IPv4 address"),
])
def test_ars548_interface_mistakes_are_named(interface, sensor_address, message) -> None:
    with pytest.raises(SourceError, match=re.escape(message)):
        ars548.resolve_interface(interface, sensor_address, LOCAL)


def test_ars548_local_interfaces_include_loopback() -> None:
    assert ars548.local_ipv4_interfaces()["lo"] == ipaddress.IPv4Interface("127.0.0.1/8")


# --- WaterScenes radar CSV replay ----------------------------------------------------------------


def write_recording(root: Path, times: list[float], rows: int = 4) -> list[RadarPoints]:
    (root / "radar").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(13)
    frames = []
    for i, t in enumerate(times):
        points = random_points(rng, rows)
        points.data[:, 0] = t
        write_radar_csv(root / "radar" / f"{i + 1:05d}.csv", points)
        frames.append(points)
    return frames


def replay_all(source: RadarCsvReplay, within_s: float = 5.0) -> tuple[list, str]:
    readings = []
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            readings += source.read(0.2)
        except SourceError as error:
            return readings, error.reason
    return readings, ""


def test_radar_csv_replays_at_the_recorded_times(tmp_path: Path) -> None:
    times = [1664246698.0 + 0.06 * i for i in range(8)]
    frames = write_recording(tmp_path, times)
    source = RadarCsvReplay(tmp_path, speed=2.0, loop=False)
    source.open()
    started = time.monotonic()
    readings, end = replay_all(source)
    elapsed = time.monotonic() - started
    assert "finished after 8 files" in end
    assert len(readings) == 8
    for reading, points in zip(readings, frames):
        np.testing.assert_allclose(reading.data["z"], points["z"])
        assert reading.data["timestamp"][0] == points["timestamp"][0]
    gaps_ms = np.diff([r.capture_mono_ns for r in readings]) / 1e6
    np.testing.assert_allclose(gaps_ms, 30.0, atol=0.01)  # 60 ms recorded, played at twice the speed
    assert elapsed >= 7 * 0.03 * 0.95


def test_radar_csv_bad_files_and_rows_are_counted_and_skipped(tmp_path: Path) -> None:
    write_recording(tmp_path, [100.0 + 0.02 * i for i in range(4)])
    (tmp_path / "radar" / "00002.csv").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00binary")
    with (tmp_path / "radar" / "00003.csv").open("a") as f:
        f.write("1,2,3\n" + ",".join(["abc"] * len(RADAR_COLUMNS)) + "\n")
    source = RadarCsvReplay(tmp_path / "radar", loop=False)
    source.open()
    readings, end = replay_all(source)
    assert "finished" in end
    assert [len(r.data) for r in readings] == [4, 4, 4]
    assert source.counters["bad_files"] == 1 and source.counters["bad_rows"] == 2


def test_radar_csv_long_pause_and_loop(tmp_path: Path) -> None:
    write_recording(tmp_path, [10.0, 10.05, 500.0])
    source = RadarCsvReplay(tmp_path, loop=True, fallback_period_s=0.02)
    source.open()
    readings = []
    deadline = time.monotonic() + 3.0
    while len(readings) < 7 and time.monotonic() < deadline:
        readings += source.read(0.2)
    gaps_ms = np.diff([r.capture_mono_ns for r in readings[:7]]) / 1e6
    np.testing.assert_allclose(gaps_ms, [50, 20, 20, 50, 20, 20], atol=0.01)  # the jump forward, then back to the start
    assert source.counters["loops"] == 2 and source.counters["time_jumps"] == 4


def test_radar_csv_missing_empty_and_unreadable_folders(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match=re.escape(str(tmp_path / "nope"))):
        RadarCsvReplay(tmp_path / "nope").open()
    (tmp_path / "radar").mkdir()
    with pytest.raises(SourceError, match="no radar CSVs in"):
        RadarCsvReplay(tmp_path).open()
    (tmp_path / "radar" / "00001.csv").write_text("")
    source = RadarCsvReplay(tmp_path)
    source.open()
    with pytest.raises(SourceError, match="none of the 1 CSVs"):
        source.read(0.1)
    assert source.counters["bad_files"] == 1


# --- built from the runtime configuration --------------------------------------------------------


def test_radar_sources_build_from_their_config_sections(tmp_path: Path) -> None:
    from edge_runtime.config import config_from_toml, load_config

    ti = config_from_toml(
        '[camera]\ndriver = "opencv"\n[radar]\ndriver = "ti_mmwave"\n'
        '[radar.ti_mmwave]\nport = "loop://"\nbaud = 115200\nsilence_timeout_s = 0.5\n'
    )
    source = TiMmwaveSerial.from_config(ti.radar)
    assert (source.port, source.baud, source._watch.after_s) == ("loop://", 115200, 0.5)
    ars = Ars548Udp.from_config(load_config().radar)
    assert (ars.address, ars.port, ars.interface, ars.sensor_address) == ("224.0.2.2", 42102, "", "10.13.1.113")
    write_recording(tmp_path, [1.0, 1.1])
    replay = config_from_toml(
        f'[camera]\ndriver = "opencv"\n[radar]\ndriver = "radar_csv"\n'
        f'[radar.radar_csv]\npath = "{tmp_path}"\nspeed = 4.0\n'
    )
    csv_source = RadarCsvReplay.from_config(replay.radar)
    assert (csv_source.path, csv_source.speed) == (tmp_path, 4.0)
    csv_source.open()
    assert len(csv_source.read(0.5)) == 1

"""TI mmWave out-of-box demo: the UART TLV stream of detected points, parsed apart from the port.

Wire format (mmWave SDK 3.x out-of-box demo, all little-endian), one packet per radar frame:

| bytes | field |
| --- | --- |
| 0-7 | magic word ``02 01 04 03 06 05 08 07`` |
| 8-39 | u32 version, totalPacketLen (header included), platform, frameNumber, timeCpuCycles, numDetectedObj, numTLVs, subFrameNumber |
| 40- | numTLVs times: u32 type, u32 length (of the value, header excluded), value |
|     | zero padding up to totalPacketLen (the demo pads to a multiple of 32 bytes) |

TLV type 1 (detected points): numDetectedObj times float32 x, y, z (m), velocity (m/s, radial);
type 7 (side info): numDetectedObj times int16 snr, noise in 0.1 dB. Other types (range profile,
heatmaps, statistics, temperature) are skipped. The sensor frame is x right, y forward (boresight),
z up; points come out in the WaterScenes radar frame (X right, Y down, Z forward). Assumptions:
velocity is the range rate (positive = moving away), as WaterScenes' doppler; the SNR stands in for
the power column.

The parser never trusts a length field: it resynchronises on the magic word after garbage, and a
packet whose lengths disagree (a TLV past the packet end, more padding than the demo writes, point
arrays that do not match numDetectedObj) is counted and skipped with its stream byte offset.
"""

from __future__ import annotations

import logging
import struct
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import serial

from edge_runtime.drivers.base import SensorReading, SilenceWatch, SourceError, count, radar_points_from_xyz
from edge_runtime.waterscenes.schema import RadarPoints

if TYPE_CHECKING:
    from edge_runtime.config import RadarConfig

log = logging.getLogger(__name__)

MAGIC = bytes((0x02, 0x01, 0x04, 0x03, 0x06, 0x05, 0x08, 0x07))
HEADER = struct.Struct("<8s8I")  # magic + 8 u32 = 40 bytes
TLV_HEADER = struct.Struct("<2I")
TLV_DETECTED_POINTS = 1
TLV_SIDE_INFO = 7
POINT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("velocity", "<f4")])
SIDE_INFO_DTYPE = np.dtype([("snr", "<i2"), ("noise", "<i2")])
PACKET_ALIGN = 32
MAX_PADDING = PACKET_ALIGN - 1
MAX_PACKET_BYTES = 1 << 20  # heatmap TLVs make big packets; more than this is a corrupt length
MAX_TLVS = 64
MAX_POINTS = 4096
# the UART has no checksum: a flipped exponent bit must not become an obstacle
MAX_RANGE_M = 1000.0
MAX_SPEED_MPS = 100.0
DEFAULT_VERSION = 0x03060004  # SDK 3.6 (informational only)
DEFAULT_PLATFORM = 0x000A6843  # IWR6843
CLI_BAUD = 115200
CLI_LINE_TIMEOUT_S = 3.0
CLI_PROMPT = "mmwDemo:/>"


class PacketError(ValueError):
    """A packet that cannot be trusted; the parser skips past its magic word."""


@dataclass(frozen=True)
class TiFrame:
    """One decoded packet; ``xyz`` in the sensor frame (x right, y forward, z up), metres."""

    frame_number: int
    sub_frame: int
    version: int
    platform: int
    time_cpu_cycles: int
    xyz: np.ndarray  # (N, 3) float64
    velocity: np.ndarray  # (N,) m/s
    snr_db: np.ndarray | None  # (N,) or None without a side-info TLV
    noise_db: np.ndarray | None
    stream_offset: int  # byte offset of the magic word in the stream

    def to_radar_points(self, timestamp: float) -> RadarPoints:
        x, y, z = self.xyz[:, 0], self.xyz[:, 1], self.xyz[:, 2]
        power = self.snr_db if self.snr_db is not None else np.full(len(x), np.nan)
        return radar_points_from_xyz(np.column_stack([x, -z, y]), self.velocity, power, timestamp)


class TlvStreamParser:
    """Bytes in any chunking -> whole frames. ``counters``: frames, bad_packets, garbage_bytes, bad_points."""

    def __init__(self) -> None:
        self.counters: dict[str, int] = {"frames": 0, "bad_packets": 0, "garbage_bytes": 0, "bad_points": 0}
        self._buffer = bytearray()
        self._offset = 0  # stream offset of _buffer[0]
        self._garbage_from: int | None = None

    def reset(self) -> None:
        """Forget buffered bytes (a reopened port starts a new stream); counters are kept."""
        self._buffer.clear()
        self._offset = 0
        self._garbage_from = None

    def feed(self, data: bytes) -> list[TiFrame]:
        self._buffer += data
        frames: list[TiFrame] = []
        while True:
            start = self._buffer.find(MAGIC)
            if start < 0:
                self._skip_garbage(max(0, len(self._buffer) - (len(MAGIC) - 1)))
                return frames
            self._skip_garbage(start)
            try:
                result = self._packet()
            except PacketError as error:
                count(self.counters, "bad_packets")
                log.warning("TI mmWave packet at stream byte %d skipped: %s", self._offset, error)
                self._consume(len(MAGIC))
                continue
            if result is None:
                return frames
            frame, size = result
            self._end_garbage()
            frames.append(frame)
            count(self.counters, "frames")
            self._consume(size)

    def _skip_garbage(self, size: int) -> None:
        if size <= 0:
            return
        if self._garbage_from is None:
            self._garbage_from = self._offset
        count(self.counters, "garbage_bytes", size)
        self._consume(size)

    def _end_garbage(self) -> None:
        if self._garbage_from is not None:
            log.info(
                "TI mmWave stream resynchronised at byte %d after %d bytes without a valid packet",
                self._offset, self._offset - self._garbage_from,
            )
            self._garbage_from = None

    def _consume(self, size: int) -> None:
        del self._buffer[:size]
        self._offset += size

    def _packet(self) -> tuple[TiFrame, int] | None:
        """The packet at the buffer start, None while bytes are missing; PacketError if corrupt."""
        buf = self._buffer
        if len(buf) < HEADER.size:
            return None
        _, version, total, platform, frame_number, cycles, num_points, num_tlvs, sub_frame = HEADER.unpack_from(buf)
        at = self._offset
        if total < HEADER.size:
            raise PacketError(f"totalPacketLen (byte {at + 12}) is {total}, smaller than the {HEADER.size}-byte header")
        if total > MAX_PACKET_BYTES:
            raise PacketError(f"totalPacketLen (byte {at + 12}) is {total}, over the {MAX_PACKET_BYTES}-byte limit")
        if num_tlvs > MAX_TLVS:
            raise PacketError(f"numTLVs (byte {at + 32}) is {num_tlvs}, over the limit of {MAX_TLVS}")
        if num_points > MAX_POINTS:
            raise PacketError(f"numDetectedObj (byte {at + 28}) is {num_points}, over the limit of {MAX_POINTS}")
        inner = buf.find(MAGIC, len(MAGIC), min(len(buf), total))  # a next packet inside this one?
        truncated = PacketError(f"truncated: the next magic word, at byte {at + inner}, lies inside the "
                                f"{total} bytes totalPacketLen claims")
        tlvs: list[tuple[int, int, int]] = []  # (type, value offset in packet, length)
        pos = HEADER.size
        for index in range(num_tlvs):
            if 0 <= inner < pos + TLV_HEADER.size:
                raise truncated
            if len(buf) < pos + TLV_HEADER.size:
                return None
            kind, length = TLV_HEADER.unpack_from(buf, pos)
            end = pos + TLV_HEADER.size + length
            if 0 <= inner < end:
                raise truncated
            if end > total:
                raise PacketError(
                    f"TLV {index} (type {kind}) at byte {at + pos} claims {length} bytes, past the packet end "
                    f"at byte {at + total} (totalPacketLen {total})"
                )
            tlvs.append((kind, pos + TLV_HEADER.size, length))
            pos = end
        if total - pos > MAX_PADDING or inner >= 0:
            raise PacketError(
                f"totalPacketLen (byte {at + 12}) is {total} but the {num_tlvs} TLVs end at {pos}: the length lies "
                f"({total - pos} padding bytes; the demo pads to a multiple of {PACKET_ALIGN})"
            )
        if len(buf) < total:
            return None
        xyz, velocity, snr, noise = self._decode_tlvs(bytes(buf[:total]), tlvs, num_points)
        frame = TiFrame(frame_number, sub_frame, version, platform, cycles, xyz, velocity, snr, noise, at)
        return frame, total

    def _decode_tlvs(
        self, packet: bytes, tlvs: list[tuple[int, int, int]], num_points: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
        at = self._offset
        values: dict[int, tuple[int, int]] = {}
        for kind, start, length in tlvs:
            if kind in (TLV_DETECTED_POINTS, TLV_SIDE_INFO):
                if kind in values:
                    raise PacketError(f"TLV type {kind} appears twice (second at byte {at + start - TLV_HEADER.size})")
                values[kind] = (start, length)
        if TLV_DETECTED_POINTS not in values:
            if num_points:
                raise PacketError(
                    f"numDetectedObj is {num_points} but there is no detected-points TLV (type 1): "
                    "enable detected objects in the demo's guiMonitor line"
                )
            return np.zeros((0, 3)), np.zeros(0), None, None
        points = self._array(packet, values[TLV_DETECTED_POINTS], POINT_DTYPE, num_points, TLV_DETECTED_POINTS)
        side = None
        if TLV_SIDE_INFO in values:
            side = self._array(packet, values[TLV_SIDE_INFO], SIDE_INFO_DTYPE, num_points, TLV_SIDE_INFO)
        xyz = np.column_stack([points["x"], points["y"], points["z"]]).astype(np.float64)
        velocity = points["velocity"].astype(np.float64)
        with np.errstate(invalid="ignore", over="ignore"):
            finite = (np.isfinite(xyz).all(axis=1) & np.isfinite(velocity)
                      & (np.linalg.norm(xyz, axis=1) <= MAX_RANGE_M) & (np.abs(velocity) <= MAX_SPEED_MPS))
        if not finite.all():
            bad = np.flatnonzero(~finite)
            count(self.counters, "bad_points", len(bad))
            first = at + values[TLV_DETECTED_POINTS][0] + int(bad[0]) * POINT_DTYPE.itemsize
            log.warning("TI mmWave packet at stream byte %d: %d points with NaN/inf or impossible fields skipped "
                        "(beyond %g m or %g m/s; first at byte %d)", at, len(bad), MAX_RANGE_M, MAX_SPEED_MPS, first)
        snr = side["snr"][finite] * 0.1 if side is not None else None
        noise = side["noise"][finite] * 0.1 if side is not None else None
        return xyz[finite], velocity[finite], snr, noise

    def _array(self, packet: bytes, where: tuple[int, int], dtype: np.dtype, num_points: int, kind: int) -> np.ndarray:
        start, length = where
        if length != num_points * dtype.itemsize:
            raise PacketError(
                f"TLV type {kind} at byte {self._offset + start - TLV_HEADER.size} has {length} bytes but "
                f"numDetectedObj {num_points} needs {num_points * dtype.itemsize}"
            )
        return np.frombuffer(packet, dtype, count=num_points, offset=start)


def encode_ti_frame(
    points: RadarPoints,
    *,
    frame_number: int = 0,
    sub_frame: int = 0,
    time_cpu_cycles: int = 0,
    noise_db: np.ndarray | None = None,
    extra_tlvs: Sequence[tuple[int, bytes]] = (),
) -> bytes:
    """A packet as the demo sends it, from points in the WaterScenes radar frame (for tests and for
    feeding the synthetic world through the real parser). ``power`` becomes the SNR (side info is
    left out when every power is NaN); ``extra_tlvs`` are appended as given."""
    x, y, z = points["x"], points["y"], points["z"]
    n = len(points)
    wire = np.zeros(n, POINT_DTYPE)
    wire["x"], wire["y"], wire["z"], wire["velocity"] = x, z, -y, points["doppler"]
    tlvs = [(TLV_DETECTED_POINTS, wire.tobytes())] if n else []
    power = points["power"]
    if n and not np.isnan(power).all():
        side = np.zeros(n, SIDE_INFO_DTYPE)
        side["snr"] = np.round(np.nan_to_num(power) * 10).clip(-32768, 32767)
        if noise_db is not None:
            side["noise"] = np.round(np.asarray(noise_db) * 10).clip(-32768, 32767)
        tlvs.append((TLV_SIDE_INFO, side.tobytes()))
    tlvs += list(extra_tlvs)
    body = b"".join(TLV_HEADER.pack(kind, len(value)) + value for kind, value in tlvs)
    total = -(-(HEADER.size + len(body)) // PACKET_ALIGN) * PACKET_ALIGN
    header = HEADER.pack(
        MAGIC, DEFAULT_VERSION, total, DEFAULT_PLATFORM, frame_number, time_cpu_cycles, n, len(tlvs), sub_frame
    )
    return (header + body).ljust(total, b"\x00")


class TiMmwaveSerial:
    """The demo's data UART (pyserial ``serial_for_url``: a device path, ``socket://host:port`` for a
    serial-to-network bridge, ``loop://`` in tests). With ``config_port`` and ``config_file`` the
    chirp configuration is sent over the CLI UART on open (which starts the sensor); without them
    the sensor must already be running."""

    def __init__(
        self,
        port: str = "/dev/ttyUSB1",
        baud: int = 921600,
        silence_timeout_s: float = 2.0,
        config_port: str = "",
        config_file: str = "",
    ) -> None:
        if bool(config_port) != bool(config_file):
            raise ValueError("config_port and config_file go together: give both (configure the radar on open) "
                             "or neither (it is already running)")
        self.port = port
        self.baud = baud
        self.config_port = config_port
        self.config_file = config_file
        self.serial: serial.SerialBase | None = None
        self.parser = TlvStreamParser()
        self.counters = self.parser.counters
        self._watch = SilenceWatch(f"TI mmWave on {port}", silence_timeout_s)

    @classmethod
    def from_config(cls, radar: RadarConfig) -> TiMmwaveSerial:
        """The source of a ``[radar]`` section with driver = "ti_mmwave"."""
        options = radar.ti_mmwave
        return cls(options.port, options.baud, options.silence_timeout_s)

    def open(self) -> None:
        if self.config_port:
            send_cli_config(self.config_port, Path(self.config_file))
        try:
            self.serial = serial.serial_for_url(self.port, baudrate=self.baud, timeout=0)
        except (serial.SerialException, ValueError) as error:
            raise SourceError(
                f"cannot open TI mmWave data port {self.port!r}: {error} (is the radar plugged in, the port "
                "the data UART (usually the second one) and the user in group dialout?)"
            ) from None
        self.parser.reset()
        self._watch.heard()

    def read(self, timeout_s: float) -> list[SensorReading]:
        if self.serial is None:
            raise SourceError(f"TI mmWave port {self.port!r} is not open")
        deadline = time.monotonic() + timeout_s
        readings: list[SensorReading] = []
        while not readings:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            chunks: list[bytes] = []
            lost: Exception | None = None
            try:
                self.serial.timeout = remaining
                chunks.append(self.serial.read(self.serial.in_waiting or 1))
                if chunks[0] and self.serial.in_waiting:
                    chunks.append(self.serial.read(self.serial.in_waiting))
            except (serial.SerialException, OSError) as error:
                lost = error  # what arrived before the loss still counts
            mono_ns, wall_s = time.monotonic_ns(), time.time()
            for frame in self.parser.feed(b"".join(chunks)):
                readings.append(SensorReading("radar", mono_ns, frame.to_radar_points(wall_s)))
            if lost is not None and not readings:
                raise SourceError(f"TI mmWave port {self.port!r} lost: {lost}")
            if lost is not None:
                break  # deliver these; the next read reports the loss
        if readings:
            self._watch.heard()
        else:
            self._watch.check()
        return readings

    def close(self) -> None:
        if self.serial is not None:
            self.serial.close()
            self.serial = None


def send_cli_config(
    port: str, config_file: Path, baud: int = CLI_BAUD, line_timeout_s: float = CLI_LINE_TIMEOUT_S
) -> None:
    """Send a chirp configuration (.cfg as TI's visualiser saves it) line by line over the CLI UART,
    waiting for the demo's "Done" after each; a refused line is a ``SourceError`` naming it."""
    try:
        lines = config_file.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise SourceError(f"{config_file}: cannot read the TI radar configuration: {error}") from None
    stripped = [(n, line.strip()) for n, line in enumerate(lines, 1)]
    commands = [(n, line) for n, line in stripped if line and not line.startswith("%")]
    if not any(command.split()[0] == "sensorStart" for _, command in commands):
        raise SourceError(f"{config_file}: no sensorStart line, so the radar would never send data; add one at the end")
    try:
        cli = serial.serial_for_url(port, baudrate=baud, timeout=0.05)
    except (serial.SerialException, ValueError) as error:
        raise SourceError(f"cannot open TI mmWave CLI port {port!r}: {error}") from None
    try:
        cli.reset_input_buffer()
        for line_no, command in commands:
            cli.write(command.encode("ascii", "replace") + b"\n")
            answer = _cli_answer(cli, line_timeout_s)
            if "Done" not in answer:
                why = answer.strip().replace("\n", " | ") or f"no answer within {line_timeout_s:g} s"
                raise SourceError(f"{config_file}:{line_no}: the radar refused `{command}` on {port}: {why}")
    except (serial.SerialException, OSError) as error:
        raise SourceError(f"TI mmWave CLI port {port!r} lost while configuring: {error}") from None
    finally:
        cli.close()
    log.info("TI mmWave configured from %s (%d commands) over %s", config_file, len(commands), port)


def _cli_answer(cli: serial.SerialBase, timeout_s: float) -> str:
    """What the CLI says until its prompt or a "Done" line, or until the timeout."""
    answer = ""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        answer += cli.read(cli.in_waiting or 1).decode("ascii", "replace").replace("\r", "")
        if CLI_PROMPT in answer or "Done\n" in answer:
            break
    return answer

"""TI mmWave radar demos: the UART TLV stream of detected points, parsed apart from the port.

Every TI demo starts a packet with the magic word ``02 01 04 03 06 05 08 07`` and a little-endian
header, but the header's size and field order differ between demos. The parser tries the known
layouts (``LAYOUTS``) and keeps the one whose TLV chain ends where the packet's own length says;
then the header version and the TLV types decide what it reads. The xWR14xx and xWR6844 layouts
are taken by the platform field alone; the people-counting layouts only when the SDK layout does
not fit and they hold at least one TLV. All integers little-endian; offsets from the magic word:

| demo | header | TLV length | read |
| --- | --- | --- | --- |
| mmWave SDK 3.x out-of-box demo, Radar Toolbox demos | 40 bytes: u32 version (8), totalPacketLen (12), platform (16), frameNumber (20), timeCpuCycles (24), numDetectedObj (28), numTLVs (32), subFrameNumber (36) | of the value | yes |
| xWR14xx demos (platform 0x...1443) | 36 bytes: the same without subFrameNumber | of the value | yes |
| xWR6844 3D people tracking (platform 0x...6844) | 44 bytes: the 40-byte fields with numDetectedObjMinor (32) before numTLVs (36) and subFrameNumber (40) | of the value | yes |
| 3D people counting lab | 48 bytes: u32 version, totalPacketLen, platform, frameNumber, subFrameNumber, chirpMargin, frameMargin, uartSentTime, trackProcessTime; u16 numTLVs (44), checksum | value + its 8-byte header | no: named, skipped |
| 2D people counting lab | 52 bytes: u32 version, platform (12), timestamp, totalPacketLen (20), frameNumber, subFrameNumber, chirpMargin, frameMargin, uartSentTime, trackProcessTime; u16 numTLVs (48), checksum | value + 8 | no: named, skipped |

TLVs are u32 type, u32 length, value; the packet is zero-padded to a multiple of 32 bytes. Read:

- type 1, detected points (SDK 3.x and later): numDetectedObj x float32 x, y, z (m), velocity (m/s);
- type 7, side info (with type 1): numDetectedObj x int16 snr, noise in 0.1 dB;
- type 1020, compressed point cloud (current IWR6843 Radar Toolbox demos): float32 elevationUnit,
  azimuthUnit, dopplerUnit, rangeUnit, snrUnit, then per point int8 elevation, int8 azimuth,
  int16 doppler, uint16 range, uint16 snr, each value times its unit (angles in radians);
  x = r cos(el) sin(az), y = r cos(el) cos(az), z = r sin(el).

Other TLV types (range profile, heatmaps, statistics, targets) are skipped. A stream this driver
cannot read is named once and its packets counted (``unsupported_packets``), never guessed at:
mmWave SDK 1.x/2.x (header version below 3.0: type 1 is then u16 count, u16 xyzQFormat and 12-byte
int16 records rangeIdx, dopplerIdx, peakVal, x, y, z, whose velocity is a Doppler bin index that
needs the chirp configuration to become m/s), the people-counting labs, and frames whose points
come in a TLV not listed above (e.g. 301 of the xWRL6432 demos, 1000 spherical points).

The sensor frame is x right, y forward (boresight), z up; points come out in the WaterScenes radar
frame (X right, Y down, Z forward). Assumptions: velocity is the range rate (positive = moving
away, as TI documents for type 1 and WaterScenes' doppler); the SNR stands in for the power column.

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
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import serial

from edge_runtime.drivers.base import SensorReading, SilenceWatch, SourceError, count, radar_points_from_xyz
from edge_runtime.runtime.logs import RateLimitedLog
from edge_runtime.waterscenes.schema import RadarPoints

if TYPE_CHECKING:
    from edge_runtime.config import RadarConfig

log = logging.getLogger(__name__)

MAGIC = bytes((0x02, 0x01, 0x04, 0x03, 0x06, 0x05, 0x08, 0x07))
TLV_HEADER = struct.Struct("<2I")
TLV_DETECTED_POINTS = 1
TLV_SIDE_INFO = 7
TLV_COMPRESSED_POINTS = 1020
OUT_OF_BOX_TLVS = frozenset(range(1, 11))  # what the SDK out-of-box demo can send
POINT_TLVS_NOT_READ = {301: "xWRL6432 point cloud", 1000: "spherical point cloud", 1010: "people-tracking target list"}
POINT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("velocity", "<f4")])
SIDE_INFO_DTYPE = np.dtype([("snr", "<i2"), ("noise", "<i2")])
POINT_UNIT_DTYPE = np.dtype([("elevation", "<f4"), ("azimuth", "<f4"), ("doppler", "<f4"), ("range", "<f4"),
                             ("snr", "<f4")])
COMPRESSED_POINT_DTYPE = np.dtype([("elevation", "i1"), ("azimuth", "i1"), ("doppler", "<i2"), ("range", "<u2"),
                                   ("snr", "<u2")])
PACKET_ALIGN = 32
MAX_PADDING = PACKET_ALIGN - 1
MAX_PACKET_BYTES = 1 << 20  # heatmap TLVs make big packets; more than this is a corrupt length
MAX_TLVS = 64
MAX_POINTS = 4096
# the UART has no checksum: a flipped exponent bit must not become an obstacle
MAX_RANGE_M = 1000.0
MAX_SPEED_MPS = 100.0
FIRST_READ_SDK_MAJOR = 3  # SDK 1.x/2.x point records are Q-format integers with Doppler bin indices
DEFAULT_VERSION = 0x03060004  # SDK 3.6 (what encode_ti_frame writes)
DEFAULT_PLATFORM = 0x000A6843  # IWR6843
CLI_BAUD = 115200
CLI_LINE_TIMEOUT_S = 3.0
CLI_PROMPT = "mmwDemo:/>"


@dataclass(frozen=True)
class HeaderLayout:
    """One demo's packet header: its fields after the magic word, in wire order (struct codes)."""

    demo: str
    fields: tuple[tuple[str, str], ...]
    tlv_length_includes_header: bool = False
    readable: bool = True
    sdk_version: bool = False  # the version field is the mmWave SDK's (major.minor.bugfix.build)
    platforms: tuple[int, ...] = ()  # only for these platforms (low 16 bits of the field), instead of the SDK's
    fallback: bool = False  # tried when the SDK layout does not fit, and only with at least one TLV

    @cached_property
    def codec(self) -> struct.Struct:
        return struct.Struct("<" + "".join(code for _, code in self.fields))

    @cached_property
    def size(self) -> int:
        return len(MAGIC) + self.codec.size

    def offset(self, name: str) -> int:
        """Byte offset of a header field from the magic word (for messages)."""
        names = [field for field, _ in self.fields]
        return len(MAGIC) + struct.calcsize("<" + "".join(code for _, code in self.fields[: names.index(name)]))

    def unpack(self, buf: bytes | bytearray) -> dict[str, int]:
        values = self.codec.unpack_from(buf, len(MAGIC))
        return dict(zip((field for field, _ in self.fields), values))


_SDK_FIELDS = (("version", "I"), ("totalPacketLen", "I"), ("platform", "I"), ("frameNumber", "I"),
               ("timeCpuCycles", "I"), ("numDetectedObj", "I"))
SDK_LAYOUT = HeaderLayout("mmWave SDK out-of-box demo (40-byte header)",
                          _SDK_FIELDS + (("numTLVs", "I"), ("subFrameNumber", "I")), sdk_version=True)
XWR14XX_LAYOUT = HeaderLayout("xWR14xx demo (36-byte header without subFrameNumber)",
                              _SDK_FIELDS + (("numTLVs", "I"),), sdk_version=True, platforms=(0x1443,))
PEOPLE_TRACKING_LAYOUT = HeaderLayout(
    "xWR6844 3D people-tracking demo (44-byte header with numDetectedObjMinor)",
    _SDK_FIELDS + (("numDetectedObjMinor", "I"), ("numTLVs", "I"), ("subFrameNumber", "I")), platforms=(0x6844,))
_COUNTING_TAIL = (("chirpMargin", "I"), ("frameMargin", "I"), ("uartSentTime", "I"), ("trackProcessTime", "I"),
                  ("numTLVs", "H"), ("checksum", "H"))
PEOPLE_COUNTING_3D_LAYOUT = HeaderLayout(
    "3D people-counting lab (48-byte header, TLV lengths include their header)",
    (("version", "I"), ("totalPacketLen", "I"), ("platform", "I"), ("frameNumber", "I"), ("subFrameNumber", "I"))
    + _COUNTING_TAIL, tlv_length_includes_header=True, readable=False, fallback=True)
PEOPLE_COUNTING_2D_LAYOUT = HeaderLayout(
    "2D people-counting lab (52-byte header, TLV lengths include their header)",
    (("version", "I"), ("platform", "I"), ("timestamp", "I"), ("totalPacketLen", "I"), ("frameNumber", "I"),
     ("subFrameNumber", "I")) + _COUNTING_TAIL, tlv_length_includes_header=True, readable=False, fallback=True)
LAYOUTS = (SDK_LAYOUT, XWR14XX_LAYOUT, PEOPLE_TRACKING_LAYOUT, PEOPLE_COUNTING_3D_LAYOUT, PEOPLE_COUNTING_2D_LAYOUT)
PLATFORM_OFFSET = 16  # where every layout but the 2D people-counting one has its platform field
HEADER_PEEK = PLATFORM_OFFSET + 4


class PacketError(ValueError):
    """A packet that cannot be trusted; the parser skips past its magic word."""


class UnsupportedPacket(ValueError):
    """A sound packet of a stream this driver does not read: skipped whole, the stream named once."""

    def __init__(self, kind: str, reason: str, size: int) -> None:
        super().__init__(reason)
        self.kind = kind  # what repeats per packet: one log line per kind and window
        self.reason = reason
        self.size = size


def describe_version(version: int) -> str:
    return f"{version >> 24}.{(version >> 16) & 0xFF}.{(version >> 8) & 0xFF}.{version & 0xFF}"


def describe_platform(platform: int) -> str:
    return f"xWR{platform & 0xFFFF:04X} (platform 0x{platform:X})"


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
    snr_db: np.ndarray | None  # (N,) or None without SNR
    noise_db: np.ndarray | None
    stream_offset: int  # byte offset of the magic word in the stream
    demo: str = SDK_LAYOUT.demo

    def to_radar_points(self, timestamp: float) -> RadarPoints:
        x, y, z = self.xyz[:, 0], self.xyz[:, 1], self.xyz[:, 2]
        power = self.snr_db if self.snr_db is not None else np.full(len(x), np.nan)
        return radar_points_from_xyz(np.column_stack([x, -z, y]), self.velocity, power, timestamp)


Tlv = tuple[int, int, int]  # (type, value offset in the packet, value length)


class TlvStreamParser:
    """Bytes in any chunking -> whole frames. ``counters``: frames, bad_packets, unsupported_packets,
    garbage_bytes, bad_points; ``unsupported`` names the last stream this driver could not read."""

    def __init__(self) -> None:
        self.counters: dict[str, int] = {
            "frames": 0, "bad_packets": 0, "unsupported_packets": 0, "garbage_bytes": 0, "bad_points": 0,
        }
        self.unsupported = ""
        self._log = RateLimitedLog(log)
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
                self._log.warning("TI mmWave packet at stream byte %d skipped: %s", self._offset, error)
                self._consume(len(MAGIC))
                continue
            except UnsupportedPacket as error:
                count(self.counters, "unsupported_packets")
                self.unsupported = error.reason
                self._log.error("TI mmWave packet at stream byte %d not read: %s", self._offset, error,
                                key=("unsupported", error.kind))
                self._end_garbage()
                self._consume(error.size)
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
        """The packet at the buffer start, None while bytes are missing; PacketError if no layout
        fits it (the error is the first layout's), UnsupportedPacket if it is sound but not read."""
        buf = self._buffer
        inner = buf.find(MAGIC, len(MAGIC))  # the next packet's start bounds this one
        complete = inner >= 0
        available = inner if complete else len(buf)
        if available < HEADER_PEEK:
            if complete:
                raise PacketError(f"truncated: the next magic word, at byte {self._offset + inner}, comes "
                                  f"before the end of any header")
            return None
        platform = struct.unpack_from("<I", buf, PLATFORM_OFFSET)[0] & 0xFFFF
        layouts = [layout for layout in LAYOUTS if platform in layout.platforms] or [SDK_LAYOUT]
        layouts += [layout for layout in LAYOUTS if layout.fallback]
        first_error: PacketError | None = None
        for layout in layouts:
            try:
                bounds = self._bounds(layout, available, complete)
            except PacketError as error:
                first_error = first_error or error
                continue
            if bounds is None:
                return None
            header, total, tlvs = bounds
            return self._decode(layout, header, bytes(buf[:total]), tlvs), total
        assert first_error is not None
        raise first_error

    def _bounds(
        self, layout: HeaderLayout, available: int, complete: bool
    ) -> tuple[dict[str, int], int, list[Tlv]] | None:
        """Where the packet ends under this layout and its TLVs; None while bytes are missing."""
        buf, at = self._buffer, self._offset

        def truncated(end: int) -> PacketError:
            return PacketError(f"truncated: the next magic word, at byte {at + available}, lies inside the "
                               f"{end} bytes the {layout.demo} header claims")

        if available < layout.size:
            if complete:
                raise truncated(layout.size)
            return None
        header = layout.unpack(buf)
        total, num_tlvs = header["totalPacketLen"], header["numTLVs"]
        total_at, tlvs_at = at + layout.offset("totalPacketLen"), at + layout.offset("numTLVs")
        if total < layout.size:
            raise PacketError(f"totalPacketLen (byte {total_at}) is {total}, smaller than the "
                              f"{layout.size}-byte header")
        if total > MAX_PACKET_BYTES:
            raise PacketError(f"totalPacketLen (byte {total_at}) is {total}, over the {MAX_PACKET_BYTES}-byte limit")
        if num_tlvs > MAX_TLVS:
            raise PacketError(f"numTLVs (byte {tlvs_at}) is {num_tlvs}, over the limit of {MAX_TLVS}")
        if layout.fallback and not num_tlvs:
            raise PacketError(f"numTLVs (byte {tlvs_at}) is 0: too little to tell the {layout.demo} apart")
        if header.get("numDetectedObj", 0) > MAX_POINTS:
            raise PacketError(f"numDetectedObj (byte {at + layout.offset('numDetectedObj')}) is "
                              f"{header['numDetectedObj']}, over the limit of {MAX_POINTS}")
        own_header = TLV_HEADER.size if layout.tlv_length_includes_header else 0
        tlvs: list[Tlv] = []
        pos = layout.size
        for index in range(num_tlvs):
            if available < pos + TLV_HEADER.size:
                if complete:
                    raise truncated(total)
                return None
            kind, length = TLV_HEADER.unpack_from(buf, pos)
            end = pos + TLV_HEADER.size + length - own_header
            if length < own_header:
                raise PacketError(f"TLV {index} (type {kind}) at byte {at + pos} claims {length} bytes, less than "
                                  f"its own {own_header}-byte header")
            if end > total:
                raise PacketError(
                    f"TLV {index} (type {kind}) at byte {at + pos} claims {length} bytes, past the packet end "
                    f"at byte {at + total} (totalPacketLen {total})"
                )
            tlvs.append((kind, pos + TLV_HEADER.size, length - own_header))
            pos = end
        if total - pos > MAX_PADDING:
            raise PacketError(
                f"totalPacketLen (byte {total_at}) is {total} but the {num_tlvs} TLVs end at {pos}: the length lies "
                f"({total - pos} padding bytes; the demo pads to a multiple of {PACKET_ALIGN})"
            )
        if available < total:
            if complete:
                raise truncated(total)
            return None
        return header, total, tlvs

    def _decode(self, layout: HeaderLayout, header: dict[str, int], packet: bytes, tlvs: list[Tlv]) -> TiFrame:
        """The frame of a packet whose bounds hold; UnsupportedPacket for what this driver does not read."""
        at, total = self._offset, len(packet)
        version, platform = header["version"], header["platform"]
        stream = f"{layout.demo}, {describe_platform(platform)}, header version 0x{version:08X}"
        if not layout.readable:
            raise UnsupportedPacket("demo", f"{layout.demo} stream ({describe_platform(platform)}): this driver "
                                    "does not read the people-counting labs; run a demo that sends TLV 1 (SDK 3.x "
                                    "out-of-box) or 1020 (compressed point cloud)", total)
        if layout.sdk_version and version >> 24 < FIRST_READ_SDK_MAJOR:
            version_at = at + layout.offset("version")
            raise UnsupportedPacket(
                "sdk", f"mmWave SDK {describe_version(version)} stream ({stream} at byte {version_at}): "
                "SDK 1.x/2.x send positions in Q format with Doppler bin indices (velocity needs the chirp "
                "configuration), which this driver does not read; flash an SDK 3.x or later demo", total)
        values: dict[int, tuple[int, int]] = {}
        for kind, start, length in tlvs:
            if kind in values and kind in (TLV_DETECTED_POINTS, TLV_SIDE_INFO, TLV_COMPRESSED_POINTS):
                raise PacketError(f"TLV type {kind} appears twice (second at byte {at + start - TLV_HEADER.size})")
            values.setdefault(kind, (start, length))
        num_points = header.get("numDetectedObj", 0)
        if TLV_DETECTED_POINTS in values and TLV_COMPRESSED_POINTS in values:
            raise PacketError(f"both a detected-points TLV (type 1) and a compressed one (type 1020), at bytes "
                              f"{at + values[1][0] - TLV_HEADER.size} and {at + values[1020][0] - TLV_HEADER.size}")
        if TLV_DETECTED_POINTS in values:
            xyz, velocity, snr, noise = self._points(packet, values, num_points)
        elif TLV_COMPRESSED_POINTS in values:
            xyz, velocity, snr, noise = self._compressed_points(packet, values[TLV_COMPRESSED_POINTS])
        elif num_points:
            raise self._no_points(stream, values, num_points, total)
        else:
            xyz, velocity, snr, noise = np.zeros((0, 3)), np.zeros(0), None, None
        return TiFrame(header["frameNumber"], header.get("subFrameNumber", 0), version, platform,
                       header.get("timeCpuCycles", 0), xyz, velocity, snr, noise, at, layout.demo)

    def _no_points(self, stream: str, values: dict[int, tuple[int, int]], num_points: int, total: int) -> Exception:
        """Why a frame that says it has points carries none this driver reads."""
        kinds = sorted(values)
        named = [f"{kind} ({POINT_TLVS_NOT_READ[kind]})" for kind in kinds if kind in POINT_TLVS_NOT_READ]
        if named:
            return UnsupportedPacket("tlv", f"{stream}: its points come as TLV {', '.join(named)}, which this "
                                     "driver does not read (it reads TLV 1 and 1020)", total)
        if set(kinds) <= OUT_OF_BOX_TLVS:
            return PacketError(f"numDetectedObj is {num_points} but there is no detected-points TLV (type 1; TLVs "
                               f"present: {kinds or 'none'}): the out-of-box demo sends it when the first field of "
                               "its guiMonitor line is 1")
        return UnsupportedPacket("tlv", f"{stream}: numDetectedObj is {num_points} but none of its TLVs (types "
                                 f"{kinds}) carries points this driver reads (TLV 1 or 1020)", total)

    def _points(
        self, packet: bytes, values: dict[int, tuple[int, int]], num_points: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
        points = self._array(packet, values[TLV_DETECTED_POINTS], POINT_DTYPE, num_points, TLV_DETECTED_POINTS)
        side = None
        if TLV_SIDE_INFO in values:
            side = self._array(packet, values[TLV_SIDE_INFO], SIDE_INFO_DTYPE, num_points, TLV_SIDE_INFO)
        xyz = np.column_stack([points["x"], points["y"], points["z"]]).astype(np.float64)
        keep = self._plausible(xyz, points["velocity"].astype(np.float64), values[TLV_DETECTED_POINTS][0],
                               POINT_DTYPE.itemsize)
        snr = side["snr"][keep] * 0.1 if side is not None else None
        noise = side["noise"][keep] * 0.1 if side is not None else None
        return xyz[keep], points["velocity"][keep].astype(np.float64), snr, noise

    def _compressed_points(
        self, packet: bytes, where: tuple[int, int]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, None]:
        start, length = where
        points_bytes = length - POINT_UNIT_DTYPE.itemsize
        if points_bytes < 0 or points_bytes % COMPRESSED_POINT_DTYPE.itemsize:
            raise PacketError(
                f"TLV type {TLV_COMPRESSED_POINTS} at byte {self._offset + start - TLV_HEADER.size} has {length} "
                f"bytes: not its {POINT_UNIT_DTYPE.itemsize}-byte units plus whole "
                f"{COMPRESSED_POINT_DTYPE.itemsize}-byte points"
            )
        unit = np.frombuffer(packet, POINT_UNIT_DTYPE, count=1, offset=start)[0].astype(
            [(name, np.float64) for name in POINT_UNIT_DTYPE.names])
        points = np.frombuffer(packet, COMPRESSED_POINT_DTYPE, count=points_bytes // COMPRESSED_POINT_DTYPE.itemsize,
                               offset=start + POINT_UNIT_DTYPE.itemsize)
        with np.errstate(invalid="ignore", over="ignore"):
            r = points["range"] * unit["range"]
            azimuth, elevation = points["azimuth"] * unit["azimuth"], points["elevation"] * unit["elevation"]
            xyz = np.column_stack([r * np.cos(elevation) * np.sin(azimuth), r * np.cos(elevation) * np.cos(azimuth),
                                   r * np.sin(elevation)])
            velocity = points["doppler"] * unit["doppler"]
        keep = self._plausible(xyz, velocity, start + POINT_UNIT_DTYPE.itemsize, COMPRESSED_POINT_DTYPE.itemsize)
        return xyz[keep], velocity[keep], (points["snr"] * unit["snr"])[keep], None

    def _plausible(self, xyz: np.ndarray, velocity: np.ndarray, first_point_at: int, point_size: int) -> np.ndarray:
        """Which points to keep: finite, within range and speed (a corrupted float or unit is counted)."""
        with np.errstate(invalid="ignore", over="ignore"):
            keep = (np.isfinite(xyz).all(axis=1) & np.isfinite(velocity)
                    & (np.linalg.norm(xyz, axis=1) <= MAX_RANGE_M) & (np.abs(velocity) <= MAX_SPEED_MPS))
        if not keep.all():
            bad = np.flatnonzero(~keep)
            count(self.counters, "bad_points", len(bad))
            self._log.warning(
                "TI mmWave packet at stream byte %d: %d points with NaN/inf or impossible fields skipped "
                "(beyond %g m or %g m/s; first at byte %d)", self._offset, len(bad), MAX_RANGE_M, MAX_SPEED_MPS,
                self._offset + first_point_at + int(bad[0]) * point_size)
        return keep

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
    total = -(-(SDK_LAYOUT.size + len(body)) // PACKET_ALIGN) * PACKET_ALIGN
    header = MAGIC + SDK_LAYOUT.codec.pack(
        DEFAULT_VERSION, total, DEFAULT_PLATFORM, frame_number, time_cpu_cycles, n, len(tlvs), sub_frame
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
            self._check_silence()
        return readings

    def _check_silence(self) -> None:
        """A silent radar is lost; one that talks in a format we do not read is lost for that reason."""
        try:
            self._watch.check()
        except SourceError as error:
            if self.parser.unsupported:
                raise SourceError(f"{error.reason}: it sends {self.parser.unsupported}") from None
            raise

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

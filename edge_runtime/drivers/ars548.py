"""Continental ARS548 RDI: DetectionList datagrams over UDP, parsed apart from the socket.

Continental's interface document is not available to us. The layout below is the one we implement,
reconstructed from the public facts (big-endian, 8-byte header ServiceID/MethodID/PayloadLength,
MethodID 336, 35,336-byte datagrams, up to 800 detections with range, azimuth, elevation, radial
velocity and RCS) and from open-source drivers. It lives in one table in the code
(``HEADER_LAYOUT``, ``DETECTION_LAYOUT``, ``TRAILER_LAYOUT``): correct it there, and the test that
compares the tables below with the code will say where this text needs the same correction.
Fields marked (A) are assumptions.

Datagram (big-endian, 35,336 bytes):

| offset | field | type | meaning |
| --- | --- | --- | --- |
| 0 | ServiceID | u16 | (A) not checked |
| 2 | MethodID | u16 | 336 DetectionList; 329 ObjectList and 380 Status are ignored |
| 4 | PayloadLength | u32 | bytes after these 8: 35,328 |
| 8 | ClientID | u16 | (A) SOME/IP request id, not used |
| 10 | SessionID | u16 | (A) not used |
| 12 | ProtocolVersion | u8 | (A) not used |
| 13 | InterfaceVersion | u8 | (A) not used |
| 14 | MessageType | u8 | (A) not used |
| 15 | ReturnCode | u8 | (A) not used |
| 16 | CRC | u64 | (A) E2E protection, not verified |
| 24 | Length | u32 | (A) E2E length, not checked |
| 28 | SQC | u32 | (A) E2E sequence counter, reported as ``sequence`` |
| 32 | DataID | u32 | (A) not used |
| 36 | Timestamp_Nanoseconds | u32 | sensor time, nanoseconds part |
| 40 | Timestamp_Seconds | u32 | sensor time, seconds part |
| 44 | Timestamp_SyncStatus | u8 | (A) time sync state, reported as is |
| 45 | EventDataQualifier | u32 | (A) not used |
| 49 | ExtendedQualifier | u8 | (A) not used |
| 50 | Origin_InvalidFlags | u16 | (A) sensor mounting, not used |
| 52 | Origin_Xpos | f32 | (A) not used |
| 56 | Origin_Xstd | f32 | (A) not used |
| 60 | Origin_Ypos | f32 | (A) not used |
| 64 | Origin_Ystd | f32 | (A) not used |
| 68 | Origin_Zpos | f32 | (A) not used |
| 72 | Origin_Zstd | f32 | (A) not used |
| 76 | Origin_Roll | f32 | (A) not used |
| 80 | Origin_Rollstd | f32 | (A) not used |
| 84 | Origin_Pitch | f32 | (A) not used |
| 88 | Origin_Pitchstd | f32 | (A) not used |
| 92 | Origin_Yaw | f32 | (A) not used |
| 96 | Origin_Yawstd | f32 | (A) not used |
| 100 | List_InvalidFlags | u8 | (A) not used |
| 101 | detections | 800 x 44 bytes | records below, the first List_NumOfDetections used |
| 35301 | List_RadVelDomain_Min | f32 | (A) not used |
| 35305 | List_RadVelDomain_Max | f32 | (A) not used |
| 35309 | List_NumOfDetections | u32 | at most 800 |
| 35313 | Aln_AzimuthCorrection | f32 | (A) not used |
| 35317 | Aln_ElevationCorrection | f32 | (A) not used |
| 35321 | Aln_Status | u8 | (A) not used |
| 35322 | reserved | 14 bytes | (A) padding to 35,336 |

Detection record (44 bytes, offsets within the record):

| offset | field | type | meaning |
| --- | --- | --- | --- |
| +0 | f_AzimuthAngle | f32 | rad, (A) positive to the left (ISO 8855: x forward, y left, z up) |
| +4 | f_AzimuthAngleSTD | f32 | rad |
| +8 | u_InvalidFlags | u8 | bits 0x01 range, 0x04 azimuth, 0x10 elevation, 0x40 range rate invalid: skipped; 0x02, 0x08, 0x20, 0x80 only their STD: kept, counted |
| +9 | f_ElevationAngle | f32 | rad, positive up |
| +13 | f_ElevationAngleSTD | f32 | rad |
| +17 | f_Range | f32 | m, from the sensor |
| +21 | f_RangeSTD | f32 | m |
| +25 | f_RangeRate | f32 | m/s, (A) positive = moving away, as WaterScenes' doppler |
| +29 | f_RangeRateSTD | f32 | m/s |
| +33 | s_RCS | i8 | dBsm, used as the power column |
| +34 | u_MeasurementID | u16 | |
| +36 | u_PositivePredictiveValue | u8 | % |
| +37 | u_Classification | u8 | |
| +38 | u_MultiTargetProbability | u8 | % |
| +39 | u_ObjectID | u16 | |
| +41 | u_AmbiguityFlag | u8 | |
| +42 | u_SortIndex | u16 | |

Points come out in the WaterScenes radar frame (X right, Y down, Z forward) relative to the sensor.
The range-rate and azimuth signs are assumptions no public source states; docs/drivers.md says how
an installer checks them on the water (a target moving away, a target on the right).
The timestamp column is the receive wall time (the sensor clock is only meaningful when it is
synchronised); the sensor time travels on ``Ars548DetectionList``.
"""

from __future__ import annotations

import fcntl
import ipaddress
import logging
import select
import socket
import struct
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from edge_runtime.drivers.base import SensorReading, SilenceWatch, SourceError, count, radar_points_from_xyz
from edge_runtime.runtime.logs import RateLimitedLog
from edge_runtime.waterscenes.schema import RadarPoints

if TYPE_CHECKING:
    from edge_runtime.config import RadarConfig

log = logging.getLogger(__name__)

WIRE_TYPES = {"u8": ">u1", "i8": ">i1", "u16": ">u2", "u32": ">u4", "u64": ">u8", "f32": ">f4"}

# THE layout: (field, wire type) in wire order; offsets follow from the sizes.
HEADER_LAYOUT: tuple[tuple[str, str], ...] = (
    ("ServiceID", "u16"), ("MethodID", "u16"), ("PayloadLength", "u32"),
    ("ClientID", "u16"), ("SessionID", "u16"), ("ProtocolVersion", "u8"), ("InterfaceVersion", "u8"),
    ("MessageType", "u8"), ("ReturnCode", "u8"),
    ("CRC", "u64"), ("Length", "u32"), ("SQC", "u32"), ("DataID", "u32"),
    ("Timestamp_Nanoseconds", "u32"), ("Timestamp_Seconds", "u32"), ("Timestamp_SyncStatus", "u8"),
    ("EventDataQualifier", "u32"), ("ExtendedQualifier", "u8"), ("Origin_InvalidFlags", "u16"),
    ("Origin_Xpos", "f32"), ("Origin_Xstd", "f32"), ("Origin_Ypos", "f32"), ("Origin_Ystd", "f32"),
    ("Origin_Zpos", "f32"), ("Origin_Zstd", "f32"), ("Origin_Roll", "f32"), ("Origin_Rollstd", "f32"),
    ("Origin_Pitch", "f32"), ("Origin_Pitchstd", "f32"), ("Origin_Yaw", "f32"), ("Origin_Yawstd", "f32"),
    ("List_InvalidFlags", "u8"),
)
DETECTION_LAYOUT: tuple[tuple[str, str], ...] = (
    ("f_AzimuthAngle", "f32"), ("f_AzimuthAngleSTD", "f32"), ("u_InvalidFlags", "u8"),
    ("f_ElevationAngle", "f32"), ("f_ElevationAngleSTD", "f32"), ("f_Range", "f32"), ("f_RangeSTD", "f32"),
    ("f_RangeRate", "f32"), ("f_RangeRateSTD", "f32"), ("s_RCS", "i8"), ("u_MeasurementID", "u16"),
    ("u_PositivePredictiveValue", "u8"), ("u_Classification", "u8"), ("u_MultiTargetProbability", "u8"),
    ("u_ObjectID", "u16"), ("u_AmbiguityFlag", "u8"), ("u_SortIndex", "u16"),
)
TRAILER_LAYOUT: tuple[tuple[str, str], ...] = (
    ("List_RadVelDomain_Min", "f32"), ("List_RadVelDomain_Max", "f32"), ("List_NumOfDetections", "u32"),
    ("Aln_AzimuthCorrection", "f32"), ("Aln_ElevationCorrection", "f32"), ("Aln_Status", "u8"),
)
DATAGRAM_BYTES = 35336
HEADER_BYTES = 8  # ServiceID, MethodID, PayloadLength: what PayloadLength does not count
MAX_DETECTIONS = 800
METHOD_DETECTION_LIST = 336
IGNORED_METHODS = {329: "ObjectList", 380: "Status"}
# u_InvalidFlags: one bit per measured quantity and one per its standard deviation (as the open-source
# drivers name them). The measurement bits make a detection unusable; a missing STD does not.
INVALID_RANGE, INVALID_RANGE_STD, INVALID_AZIMUTH, INVALID_AZIMUTH_STD = 0x01, 0x02, 0x04, 0x08
INVALID_ELEVATION, INVALID_ELEVATION_STD, INVALID_RANGE_RATE, INVALID_RANGE_RATE_STD = 0x10, 0x20, 0x40, 0x80
INVALID_MEASUREMENT_MASK = INVALID_RANGE | INVALID_AZIMUTH | INVALID_ELEVATION | INVALID_RANGE_RATE
INVALID_STD_MASK = INVALID_RANGE_STD | INVALID_AZIMUTH_STD | INVALID_ELEVATION_STD | INVALID_RANGE_RATE_STD
MAX_DATAGRAMS_PER_READ = 64  # a flood cannot keep read() from returning
MAX_RANGE_M = 1500.0  # (A) the sensor's range limit; beyond it (or beyond the speed limit) a field is corrupt
MAX_RANGE_RATE_MPS = 100.0  # (A)


def _dtype(layout: tuple[tuple[str, str], ...]) -> np.dtype:
    return np.dtype([(name, WIRE_TYPES[kind]) for name, kind in layout])


HEADER_DTYPE = _dtype(HEADER_LAYOUT)
DETECTION_DTYPE = _dtype(DETECTION_LAYOUT)
TRAILER_DTYPE = _dtype(TRAILER_LAYOUT)
DETECTIONS_OFFSET = HEADER_DTYPE.itemsize
TRAILER_OFFSET = DETECTIONS_OFFSET + MAX_DETECTIONS * DETECTION_DTYPE.itemsize
RESERVED_BYTES = DATAGRAM_BYTES - TRAILER_OFFSET - TRAILER_DTYPE.itemsize
if RESERVED_BYTES < 0:
    raise RuntimeError(f"ARS548 layout tables add up to {DATAGRAM_BYTES - RESERVED_BYTES} bytes, over {DATAGRAM_BYTES}")


def field_offset(name: str) -> int:
    """Byte offset of a header or trailer field in the datagram (for error messages and tests)."""
    if name in HEADER_DTYPE.names:
        return HEADER_DTYPE.fields[name][1]
    return TRAILER_OFFSET + TRAILER_DTYPE.fields[name][1]


class PacketError(ValueError):
    """A datagram that cannot be trusted; the message names the byte offset."""


@dataclass(frozen=True)
class Ars548DetectionList:
    """The usable detections of one datagram, in the sensor's own terms (angles in radians)."""

    sensor_time_ns: int
    sync_status: int
    sequence: int
    range_m: np.ndarray
    azimuth_rad: np.ndarray
    elevation_rad: np.ndarray
    range_rate_mps: np.ndarray
    rcs_dbsm: np.ndarray
    invalid_detections: int  # a measurement flagged invalid by the sensor: skipped
    std_invalid_detections: int  # kept: only a standard deviation flagged invalid
    bad_detections: int  # NaN, non-positive or out-of-range range, angles or velocity
    first_bad_byte: int | None = None  # datagram offset of the first of those

    def to_radar_points(self, timestamp: float) -> RadarPoints:
        r, az, el = self.range_m, self.azimuth_rad, self.elevation_rad
        forward, left, up = r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)
        xyz = np.column_stack([-left, -up, forward])  # WaterScenes: X right, Y down, Z forward
        return radar_points_from_xyz(xyz, self.range_rate_mps, self.rcs_dbsm, timestamp)


def parse_datagram(data: bytes) -> Ars548DetectionList | None:
    """A DetectionList datagram -> its detections; None for the other messages the sensor sends on
    the same port (object list, status); ``PacketError`` naming the byte offset for anything else."""
    if len(data) < HEADER_BYTES:
        raise PacketError(f"{len(data)}-byte datagram, shorter than the {HEADER_BYTES}-byte header")
    service_id, method_id, payload_length = struct.unpack_from(">HHI", data)
    if method_id in IGNORED_METHODS:
        return None
    if method_id != METHOD_DETECTION_LIST:
        raise PacketError(f"MethodID at byte 2 is {method_id}: not a DetectionList ({METHOD_DETECTION_LIST}) "
                          f"nor {', '.join(f'{k} {v}' for k, v in IGNORED_METHODS.items())} (ServiceID {service_id})")
    if payload_length != len(data) - HEADER_BYTES:
        raise PacketError(f"PayloadLength at byte 4 says {payload_length} but {len(data) - HEADER_BYTES} bytes "
                          "follow the header (truncated datagram or a length that lies)")
    if len(data) != DATAGRAM_BYTES:
        raise PacketError(f"DetectionList of {len(data)} bytes, expected {DATAGRAM_BYTES}")
    header = np.frombuffer(data, HEADER_DTYPE, count=1)[0]
    trailer = np.frombuffer(data, TRAILER_DTYPE, count=1, offset=TRAILER_OFFSET)[0]
    n = int(trailer["List_NumOfDetections"])
    if n > MAX_DETECTIONS:
        raise PacketError(f"List_NumOfDetections at byte {field_offset('List_NumOfDetections')} is {n}, "
                          f"more than {MAX_DETECTIONS}")
    records = np.frombuffer(data, DETECTION_DTYPE, count=n, offset=DETECTIONS_OFFSET)
    r = records["f_Range"].astype(np.float64)
    az = records["f_AzimuthAngle"].astype(np.float64)
    el = records["f_ElevationAngle"].astype(np.float64)
    rate = records["f_RangeRate"].astype(np.float64)
    invalid = (records["u_InvalidFlags"] & INVALID_MEASUREMENT_MASK) != 0
    with np.errstate(invalid="ignore"):
        plausible = ((r > 0) & (r <= MAX_RANGE_M) & (np.abs(az) <= np.pi) & (np.abs(el) <= np.pi / 2)
                     & (np.abs(rate) <= MAX_RANGE_RATE_MPS))  # NaN fails every comparison
    bad = ~plausible & ~invalid
    keep = ~(invalid | bad)
    return Ars548DetectionList(
        sensor_time_ns=int(header["Timestamp_Seconds"]) * 1_000_000_000 + int(header["Timestamp_Nanoseconds"]),
        sync_status=int(header["Timestamp_SyncStatus"]),
        sequence=int(header["SQC"]),
        range_m=r[keep],
        azimuth_rad=az[keep],
        elevation_rad=el[keep],
        range_rate_mps=rate[keep],
        rcs_dbsm=records["s_RCS"][keep].astype(np.float64),
        invalid_detections=int(invalid.sum()),
        std_invalid_detections=int((((records["u_InvalidFlags"] & INVALID_STD_MASK) != 0) & keep).sum()),
        bad_detections=int(bad.sum()),
        first_bad_byte=DETECTIONS_OFFSET + int(np.argmax(bad)) * DETECTION_DTYPE.itemsize if bad.any() else None,
    )


def encode_ars548_detections(
    points: RadarPoints,
    *,
    sensor_time_ns: int = 0,
    sequence: int = 0,
    invalid_flags: np.ndarray | None = None,
) -> bytes:
    """A DetectionList datagram from points in the WaterScenes radar frame (for tests and for feeding
    the synthetic world through the real parser); ``power`` becomes the RCS."""
    n = len(points)
    if n > MAX_DETECTIONS:
        raise ValueError(f"{n} points: a DetectionList carries at most {MAX_DETECTIONS}")
    forward, left, up = points["z"], -points["x"], -points["y"]
    header = np.zeros(1, HEADER_DTYPE)
    header["MethodID"] = METHOD_DETECTION_LIST
    header["PayloadLength"] = DATAGRAM_BYTES - HEADER_BYTES
    header["SQC"] = sequence
    header["Timestamp_Seconds"], header["Timestamp_Nanoseconds"] = divmod(sensor_time_ns, 1_000_000_000)
    records = np.zeros(MAX_DETECTIONS, DETECTION_DTYPE)
    with np.errstate(invalid="ignore"):
        records["f_Range"][:n] = np.sqrt(forward**2 + left**2 + up**2)
        records["f_AzimuthAngle"][:n] = np.arctan2(left, forward)
        records["f_ElevationAngle"][:n] = np.arctan2(up, np.hypot(forward, left))
    records["f_RangeRate"][:n] = points["doppler"]
    records["s_RCS"][:n] = np.round(np.nan_to_num(points["power"])).clip(-128, 127)
    records["u_SortIndex"][:n] = np.arange(n)
    if invalid_flags is not None:
        records["u_InvalidFlags"][:n] = invalid_flags
    trailer = np.zeros(1, TRAILER_DTYPE)
    trailer["List_NumOfDetections"] = n
    return header.tobytes() + records.tobytes() + trailer.tobytes() + bytes(RESERVED_BYTES)


SIOCGIFADDR, SIOCGIFNETMASK = 0x8915, 0x891B  # Linux ioctls: an interface's IPv4 address and netmask
ANY_INTERFACE = "0.0.0.0"


def local_ipv4_interfaces() -> dict[str, ipaddress.IPv4Interface]:
    """Interface name -> its (primary) IPv4 address and netmask, for every interface that has one."""
    found: dict[str, ipaddress.IPv4Interface] = {}
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        for _, name in socket.if_nameindex():
            request = struct.pack("256s", name.encode()[:15])
            try:
                address = socket.inet_ntoa(fcntl.ioctl(probe.fileno(), SIOCGIFADDR, request)[20:24])
                netmask = socket.inet_ntoa(fcntl.ioctl(probe.fileno(), SIOCGIFNETMASK, request)[20:24])
            except OSError:  # no IPv4 address on this one
                continue
            found[name] = ipaddress.IPv4Interface(f"{address}/{netmask}")
    return found


@dataclass(frozen=True)
class JoinInterface:
    """Where to join the multicast group: ``address`` goes to IP_ADD_MEMBERSHIP, ``why`` to the log."""

    address: str
    why: str
    guessed: bool = False  # 0.0.0.0 because nothing better was found: worth a warning


def resolve_interface(
    interface: str, sensor_address: str, interfaces: dict[str, ipaddress.IPv4Interface] | None = None
) -> JoinInterface:
    """The local interface facing the radar: ``interface`` as a name (eth1) or a local IPv4 address;
    "" = the one whose subnet holds ``sensor_address`` (the radar's own address); 0.0.0.0 = let the
    kernel choose (the default route's interface, which need not face the radar)."""
    interfaces = local_ipv4_interfaces() if interfaces is None else interfaces
    listing = ", ".join(f"{name} {net.with_prefixlen}" for name, net in interfaces.items()) or "none with IPv4"
    kernel = "the kernel picks the interface (the default route's, which need not face the radar)"
    if interface == ANY_INTERFACE:
        return JoinInterface(ANY_INTERFACE, f"0.0.0.0 as configured: {kernel}")
    if interface:
        for name, net in interfaces.items():
            if interface in (name, str(net.ip)):
                return JoinInterface(str(net.ip), f"{name} ({net.ip}), as configured")
        raise SourceError(f"ARS548 interface {interface!r} is neither the name nor the IPv4 address of an interface "
                          f"of this machine ({listing}); set radar.ars548.interface to the one facing the radar")
    if not sensor_address:
        return JoinInterface(ANY_INTERFACE, f"0.0.0.0: neither interface nor sensor_address is set, so {kernel}", True)
    try:
        sensor = ipaddress.IPv4Address(sensor_address)
    except ValueError:
        raise SourceError(f"ARS548 sensor_address {sensor_address!r} is not an IPv4 address (the radar's own "
                          "address, e.g. 10.13.1.113)") from None
    for name, net in interfaces.items():
        if sensor in net.network:
            return JoinInterface(str(net.ip), f"{name} ({net.ip}), the interface on the radar's subnet "
                                              f"{net.network} (sensor_address {sensor})")
    return JoinInterface(ANY_INTERFACE, f"0.0.0.0: no interface is on the subnet of sensor_address {sensor} "
                                        f"({listing}), so {kernel}", True)


class Ars548Udp:
    """Receives the sensor's UDP stream: ``address`` is the multicast group (joined on the interface
    ``resolve_interface`` picks from ``interface`` and ``sensor_address``) or a unicast address to bind
    (tests, a relay)."""

    def __init__(
        self,
        address: str = "224.0.2.2",
        port: int = 42102,
        interface: str = "",
        silence_timeout_s: float = 2.0,
        receive_buffer_bytes: int = 4 << 20,
        sensor_address: str = "",
    ) -> None:
        self.address = address
        self.port = port
        self.interface = interface
        self.sensor_address = sensor_address
        self.joined: JoinInterface | None = None  # where the group was joined, once open
        self.receive_buffer_bytes = receive_buffer_bytes
        self.counters: dict[str, int] = {
            "datagrams": 0, "frames": 0, "bad_datagrams": 0, "ignored_messages": 0,
            "invalid_detections": 0, "std_invalid_detections": 0, "bad_detections": 0,
        }
        self._sock: socket.socket | None = None
        self._watch = SilenceWatch(f"ARS548 on {address}:{port}", silence_timeout_s)
        self._log = RateLimitedLog(log)  # bad datagrams and detections can come 20 times a second

    @classmethod
    def from_config(cls, radar: RadarConfig) -> Ars548Udp:
        """The source of a ``[radar]`` section with driver = "ars548"."""
        options = radar.ars548
        return cls(options.address, options.port, options.interface, options.silence_timeout_s,
                   sensor_address=options.sensor_address)

    @property
    def local_address(self) -> tuple[str, int]:
        if self._sock is None:
            raise SourceError("ARS548 socket is not open")
        return self._sock.getsockname()

    def open(self) -> None:
        try:
            multicast = ipaddress.ip_address(self.address).is_multicast
        except ValueError:
            raise SourceError(
                f"ARS548 address {self.address!r} is not an IPv4 address (e.g. the group 224.0.2.2)"
            ) from None
        join = resolve_interface(self.interface, self.sensor_address) if multicast else None
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if multicast:  # other listeners (a logger, a second driver) may share the group's port
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.receive_buffer_bytes)
            sock.bind((self.address, self.port))
            if join is not None:
                membership = socket.inet_aton(self.address) + socket.inet_aton(join.address)
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, membership)
            sock.setblocking(False)
        except OSError as error:
            sock.close()
            on = f" (interface {join.why})" if join is not None else ""
            raise SourceError(
                f"cannot listen for ARS548 on {self.address}:{self.port}{on}: {error.strerror or error} "
                "(port in use, or the interface down?)"
            ) from None
        self._sock = sock
        self.joined = join
        port = sock.getsockname()[1]
        if join is None:
            log.info("ARS548: listening on %s:%d (unicast: no multicast group joined)", self.address, port)
        else:
            log.log(logging.WARNING if join.guessed else logging.INFO, "ARS548: joined multicast group %s:%d on %s",
                    self.address, port, join.why)
        self._watch.heard()

    def read(self, timeout_s: float) -> list[SensorReading]:
        if self._sock is None:
            raise SourceError(f"ARS548 socket {self.address}:{self.port} is not open")
        readings: list[SensorReading] = []
        try:
            ready, _, _ = select.select([self._sock], [], [], max(timeout_s, 0.0))
            for _ in range(MAX_DATAGRAMS_PER_READ if ready else 0):
                try:
                    data, sender = self._sock.recvfrom(65536)
                except BlockingIOError:
                    break
                reading = self._reading(data, sender)
                if reading is not None:
                    readings.append(reading)
        except OSError as error:
            raise SourceError(f"ARS548 socket {self.address}:{self.port} failed: {error.strerror or error}") from None
        if readings:
            self._watch.heard()
        else:
            self._watch.check()
        return readings

    def _reading(self, data: bytes, sender: tuple[str, int]) -> SensorReading | None:
        mono_ns, wall_s = time.monotonic_ns(), time.time()
        count(self.counters, "datagrams")
        try:
            detections = parse_datagram(data)
        except PacketError as error:
            count(self.counters, "bad_datagrams")
            self._log.warning("ARS548 datagram from %s:%d skipped: %s", sender[0], sender[1], error)
            return None
        if detections is None:
            count(self.counters, "ignored_messages")
            return None
        count(self.counters, "frames")
        count(self.counters, "invalid_detections", detections.invalid_detections)
        count(self.counters, "std_invalid_detections", detections.std_invalid_detections)
        count(self.counters, "bad_detections", detections.bad_detections)
        if detections.first_bad_byte is not None:
            self._log.warning("ARS548 DetectionList SQC %d from %s:%d: %d detections with NaN or impossible fields "
                              "skipped (first at byte %d)", detections.sequence, sender[0], sender[1],
                              detections.bad_detections, detections.first_bad_byte)
        return SensorReading("radar", mono_ns, detections.to_radar_points(wall_s))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

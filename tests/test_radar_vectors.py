"""Radar frames written from the vendors' published byte layouts, field by field, never by our encoders.

Each frame is built with ``struct.pack`` one field at a time, the comment giving the field's byte
offset from the start of the packet (TI: from the magic word; ARS548: from the datagram start) and
its meaning, followed by the values our parser must decode. A wrong offset in the parser shows as a
wrong value here, because the two sides are written independently.

TI sources of the layouts: the mmWave SDK's mmw_output.h (MmwDemo_output_message_header, 40 bytes;
xWR14xx without subFrameNumber, 36), SDK 3.x DPIF_PointCloudCartesian / DPIF_PointCloudSideInfo,
SDK 2.x MmwDemo_output_message_dataObjDescr + MmwDemo_detectedObj, and the Radar Toolbox parsers
(compressed point cloud TLV 1020, the 44-byte xWR6844 people-tracking header, the people-counting
labs' 48/52-byte headers whose TLV lengths include the TLV header). ARS548: the detection-list
layout the open-source drivers agree on.
"""

from __future__ import annotations

import logging
import math
import struct

import numpy as np
import pytest

from edge_runtime.drivers import ars548
from edge_runtime.drivers.ti_mmwave import TiMmwaveSerial, TlvStreamParser

TI_MAGIC = bytes.fromhex("0201040306050807")
SDK_3_6 = 0x03060004  # version field: major << 24 | minor << 16 | bugfix << 8 | build = 3.6.0.4
IWR6843 = 0x000A6843  # platform field


def pad_to_32(packet: bytes, fill: int = 0x00) -> bytes:
    """The demo pads every packet to a multiple of 32 bytes (MMWDEMO_OUTPUT_MSG_SEGMENT_LEN)."""
    return packet + bytes([fill]) * (-len(packet) % 32)


def sdk_header(total: int, frame: int, num_obj: int, num_tlvs: int, *, version: int = SDK_3_6,
               platform: int = IWR6843) -> bytes:
    """The 40-byte MmwDemo_output_message_header of SDK 3.x."""
    return (TI_MAGIC                              # 0   magic word 02 01 04 03 06 05 08 07
            + struct.pack("<I", version)          # 8   version
            + struct.pack("<I", total)            # 12  totalPacketLen, header and padding included
            + struct.pack("<I", platform)         # 16  platform
            + struct.pack("<I", frame)            # 20  frameNumber
            + struct.pack("<I", 987654321)        # 24  timeCpuCycles
            + struct.pack("<I", num_obj)          # 28  numDetectedObj
            + struct.pack("<I", num_tlvs)         # 32  numTLVs
            + struct.pack("<I", 0))               # 36  subFrameNumber


def parse_one(packet: bytes) -> tuple[TlvStreamParser, list]:
    parser = TlvStreamParser()
    frames = parser.feed(packet)
    return parser, frames


# --- TI mmWave SDK 3.x out-of-box demo ---------------------------------------------------------


def test_sdk3_frame_without_points_is_an_empty_sea_not_an_error() -> None:
    packet = sdk_header(total=64, frame=17, num_obj=0, num_tlvs=0)
    packet += bytes(24)                           # 40  padding to 64
    assert len(packet) == 64
    parser, frames = parse_one(packet)
    assert len(frames) == 1 and frames[0].frame_number == 17 and len(frames[0].xyz) == 0
    assert frames[0].version == SDK_3_6 and frames[0].platform == IWR6843 and frames[0].time_cpu_cycles == 987654321
    assert parser.counters["bad_packets"] == 0 and parser.counters["unsupported_packets"] == 0


def test_sdk3_frame_with_one_point_and_side_info() -> None:
    packet = sdk_header(total=96, frame=5, num_obj=1, num_tlvs=2)
    packet += struct.pack("<I", 1)                # 40  TLV type 1: detected points
    packet += struct.pack("<I", 16)               # 44  length of the value: 1 x 16 bytes
    packet += struct.pack("<f", 1.5)              # 48  x (m, right)
    packet += struct.pack("<f", 12.25)            # 52  y (m, forward)
    packet += struct.pack("<f", -0.5)             # 56  z (m, up)
    packet += struct.pack("<f", -2.0)             # 60  velocity (m/s, negative = approaching)
    packet += struct.pack("<I", 7)                # 64  TLV type 7: side info
    packet += struct.pack("<I", 4)                # 68  length: 1 x 4 bytes
    packet += struct.pack("<h", 187)              # 72  snr, 0.1 dB steps: 18.7 dB
    packet += struct.pack("<h", 52)               # 74  noise, 0.1 dB steps: 5.2 dB
    packet += bytes(20)                           # 76  padding to 96
    assert len(packet) == 96
    parser, frames = parse_one(packet)
    frame = frames[0]
    assert frame.frame_number == 5
    np.testing.assert_array_equal(frame.xyz, [[1.5, 12.25, -0.5]])
    assert frame.velocity.tolist() == [-2.0] and frame.snr_db.tolist() == pytest.approx([18.7])
    assert frame.noise_db.tolist() == pytest.approx([5.2])
    out = frame.to_radar_points(0.0)  # WaterScenes: X right, Y down, Z forward
    assert (out["x"][0], out["y"][0], out["z"][0]) == (1.5, 0.5, 12.25)
    assert out["range"][0] == pytest.approx(math.sqrt(1.5**2 + 12.25**2 + 0.5**2))
    assert out["azimuth"][0] == pytest.approx(math.degrees(math.atan2(1.5, 12.25)))
    assert out["doppler"][0] == -2.0 and out["power"][0] == pytest.approx(18.7)


def test_sdk3_frame_with_many_points_other_tlvs_and_nonzero_padding() -> None:
    points = [(-3.0, 20.0, 1.0, 0.25), (0.0, 4.5, -0.25, 0.0), (7.75, 60.0, 2.5, 5.5), (-0.5, 2.0, 0.0, -8.0),
              (10.0, 100.0, -1.0, 1.0)]
    snr = [100, 250, 90, 310, 60]
    body = struct.pack("<I", 1)                   # 40  TLV type 1: detected points
    body += struct.pack("<I", 5 * 16)             # 44  length: 5 x 16 bytes
    for x, y, z, v in points:                     # 48, 64, 80, 96, 112: float32 x, y, z, velocity
        body += struct.pack("<f", x) + struct.pack("<f", y) + struct.pack("<f", z) + struct.pack("<f", v)
    body += struct.pack("<I", 6)                  # 128 TLV type 6: statistics (skipped)
    body += struct.pack("<I", 24)                 # 132 length: 6 x u32
    body += struct.pack("<6I", 1, 2, 3, 4, 5, 6)  # 136 interFrameProcessingTime ... interFrameCPULoad
    body += struct.pack("<I", 7)                  # 160 TLV type 7: side info
    body += struct.pack("<I", 5 * 4)              # 164 length: 5 x 4 bytes
    for s in snr:                                 # 168 ... 184: int16 snr, int16 noise
        body += struct.pack("<h", s) + struct.pack("<h", 40)
    total = 40 + len(body)                        # 188, padded to 192
    packet = pad_to_32(sdk_header(total=192, frame=99, num_obj=5, num_tlvs=3) + body, fill=0xA5)
    assert len(packet) == 192 and packet[-4:] == b"\xa5" * 4
    parser, frames = parse_one(packet)
    frame = frames[0]
    np.testing.assert_array_equal(frame.xyz, [p[:3] for p in points])
    assert frame.velocity.tolist() == [p[3] for p in points]
    assert frame.snr_db.tolist() == pytest.approx([s / 10 for s in snr])
    assert parser.counters == {"frames": 1, "bad_packets": 0, "unsupported_packets": 0, "garbage_bytes": 0,
                               "bad_points": 0}


# --- TI mmWave SDK 2.x and xWR1443 ---------------------------------------------------------------


def sdk2_one_object_packet(platform: int, header_bytes: int) -> bytes:
    """A one-object SDK 2.x frame: the type-1 value is 4 + 12 = 16 bytes, the size of one SDK 3.x
    float point, so only the version tells the two apart."""
    packet = TI_MAGIC                             # 0   magic word
    packet += struct.pack("<I", 0x02010004)       # 8   version: SDK 2.1.0.4
    packet += struct.pack("<I", 64)               # 12  totalPacketLen
    packet += struct.pack("<I", platform)         # 16  platform
    packet += struct.pack("<I", 3)                # 20  frameNumber
    packet += struct.pack("<I", 0)                # 24  timeCpuCycles
    packet += struct.pack("<I", 1)                # 28  numDetectedObj
    packet += struct.pack("<I", 1)                # 32  numTLVs
    if header_bytes == 40:
        packet += struct.pack("<I", 0)            # 36  subFrameNumber (not in the xWR14xx header)
    packet += struct.pack("<I", 1)                # +0  TLV type 1: detected objects
    packet += struct.pack("<I", 16)               # +4  length of the value
    packet += struct.pack("<H", 1)                # +8  numDetetedObj (sic, TI's spelling)
    packet += struct.pack("<H", 9)                # +10 xyzQFormat: metres = value / 2**9
    packet += struct.pack("<H", 40)               # +12 rangeIdx
    packet += struct.pack("<h", -3)               # +14 dopplerIdx (a bin, not m/s)
    packet += struct.pack("<H", 1234)             # +16 peakVal
    packet += struct.pack("<h", 256)              # +18 x: 0.5 m
    packet += struct.pack("<h", 2560)             # +20 y: 5 m
    packet += struct.pack("<h", 0)                # +22 z: 0 m
    return packet.ljust(64, b"\0")                # padding to totalPacketLen


@pytest.mark.parametrize(("platform", "header_bytes", "named"), [
    (0x000A1642, 40, "mmWave SDK out-of-box demo (40-byte header), xWR1642"),
    (0x000A1443, 36, "xWR14xx demo (36-byte header without subFrameNumber), xWR1443"),
], ids=["xwr1642-sdk2", "xwr1443-sdk2"])
def test_sdk2_frame_is_named_once_and_never_becomes_a_point(platform, header_bytes, named, caplog) -> None:
    good = sdk_header(total=64, frame=4, num_obj=0, num_tlvs=0) + bytes(24)
    stream = sdk2_one_object_packet(platform, header_bytes) * 3 + good
    with caplog.at_level(logging.WARNING, logger="edge_runtime.drivers.ti_mmwave"):
        parser, frames = parse_one(stream)
    assert [f.frame_number for f in frames] == [4]  # the SDK 2.x frames gave no point at all
    assert parser.counters["unsupported_packets"] == 3
    assert parser.counters["bad_packets"] == 0 and parser.counters["garbage_bytes"] == 0  # framed whole
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1  # one clear line, the repeats counted
    assert "mmWave SDK 2.1.0.4 stream" in lines[0] and named in lines[0] and "at byte 8" in lines[0]
    assert "claims" not in lines[0] and named in parser.unsupported


def test_xwr1443_header_carrying_sdk3_points_is_read_at_byte_36() -> None:
    """The header layout comes from the platform, the record layout from the version."""
    packet = TI_MAGIC                             # 0   magic word
    packet += struct.pack("<I", 0x03000000)       # 8   version 3.0.0.0
    packet += struct.pack("<I", 64)               # 12  totalPacketLen
    packet += struct.pack("<I", 0x000A1443)       # 16  platform xWR1443
    packet += struct.pack("<I", 8)                # 20  frameNumber
    packet += struct.pack("<I", 0)                # 24  timeCpuCycles
    packet += struct.pack("<I", 1)                # 28  numDetectedObj
    packet += struct.pack("<I", 1)                # 32  numTLVs (no subFrameNumber follows)
    packet += struct.pack("<I", 1)                # 36  TLV type 1
    packet += struct.pack("<I", 16)               # 40  length
    packet += struct.pack("<4f", 0.25, 3.0, 0.0, 1.25)  # 44 x, y, z, velocity
    packet = packet.ljust(64, b"\0")              # 60  padding
    parser, frames = parse_one(packet)
    assert frames[0].frame_number == 8 and frames[0].sub_frame == 0
    np.testing.assert_array_equal(frames[0].xyz, [[0.25, 3.0, 0.0]])
    assert "xWR14xx" in frames[0].demo


def test_sdk2_stream_makes_the_lost_radar_say_why() -> None:
    source = TiMmwaveSerial("loop://", silence_timeout_s=0.3)
    source.open()
    try:
        source.serial.write(sdk2_one_object_packet(0x000A1642, 40) * 2)
        with pytest.raises(Exception, match=r"no valid frame from TI mmWave.*it sends mmWave SDK 2\.1\.0\.4 stream"):
            for _ in range(20):
                assert source.read(0.1) == []
    finally:
        source.close()


# --- TI Radar Toolbox: compressed point cloud (TLV 1020) ------------------------------------------


def compressed_tlv(points: list[tuple[int, int, int, int, int]]) -> bytes:
    value = struct.pack("<f", 2.0**-7)            # +0  elevationUnit (rad per step)
    value += struct.pack("<f", 2.0**-7)           # +4  azimuthUnit (rad per step)
    value += struct.pack("<f", 0.0625)            # +8  dopplerUnit (m/s per step)
    value += struct.pack("<f", 2.0**-8)           # +12 rangeUnit (m per step)
    value += struct.pack("<f", 0.25)              # +16 snrUnit
    for elevation, azimuth, doppler, rng, snr in points:  # +20, +28, ...: 8 bytes per point
        value += struct.pack("<b", elevation)     # +0 int8 elevation
        value += struct.pack("<b", azimuth)       # +1 int8 azimuth
        value += struct.pack("<h", doppler)       # +2 int16 doppler
        value += struct.pack("<H", rng)           # +4 uint16 range
        value += struct.pack("<H", snr)           # +6 uint16 snr
    return struct.pack("<I", 1020) + struct.pack("<I", len(value)) + value


def test_compressed_point_cloud_tlv_1020() -> None:
    points = [(-4, 20, -24, 2560, 60),            # el -0.03125 rad, az 0.15625 rad, -1.5 m/s, 10 m, snr 15
              (0, -40, 16, 5120, 100)]            # el 0, az -0.3125 rad (left), 1 m/s, 20 m, snr 25
    body = compressed_tlv(points)                 # 40  TLV 1020: 8-byte header + 20 + 2 x 8 bytes
    body += struct.pack("<I", 1010)               # 84  TLV 1010: target list (skipped)
    body += struct.pack("<I", 112)                # 88  length: one target, u32 tid + 27 float32
    body += struct.pack("<I", 1) + struct.pack("<27f", *range(27))  # 92
    packet = pad_to_32(sdk_header(total=224, frame=21, num_obj=2, num_tlvs=2, version=0x03050004) + body)
    assert len(packet) == 224
    parser, frames = parse_one(packet)
    frame = frames[0]
    r, az, el = np.array([10.0, 20.0]), np.array([0.15625, -0.3125]), np.array([-0.03125, 0.0])
    expected = np.column_stack([r * np.cos(el) * np.sin(az), r * np.cos(el) * np.cos(az), r * np.sin(el)])
    np.testing.assert_allclose(frame.xyz, expected, rtol=1e-12)
    assert frame.velocity.tolist() == [-1.5, 1.0] and frame.snr_db.tolist() == [15.0, 25.0]
    out = frame.to_radar_points(0.0)
    np.testing.assert_allclose(out["range"], r, rtol=1e-12)
    np.testing.assert_allclose(out["azimuth"], np.degrees(az), rtol=1e-9)  # right is positive, as TI's x
    np.testing.assert_allclose(out["elevation"], np.degrees(el), atol=1e-9)
    assert parser.counters["bad_packets"] == 0


def test_compressed_tlv_of_a_bad_length_names_its_byte(caplog) -> None:
    tlv = bytearray(compressed_tlv([(0, 0, 0, 100, 1)]))
    struct.pack_into("<I", tlv, 4, 27)            # length 27: not 20 + a multiple of 8
    tlv = bytes(tlv[:8 + 27])
    packet = pad_to_32(sdk_header(total=96, frame=1, num_obj=1, num_tlvs=1) + tlv)
    parser, frames = parse_one(packet)
    assert frames == [] and parser.counters["bad_packets"] == 1
    assert "TLV type 1020 at byte 40 has 27 bytes" in caplog.text


def test_people_tracking_44_byte_header_with_tlv_1020() -> None:
    tlv = compressed_tlv([(0, 0, 8, 1280, 40)])   # straight ahead, 5 m, 0.5 m/s away, snr 10
    packet = TI_MAGIC                             # 0   magic word
    packet += struct.pack("<I", 0x06000000)       # 8   version
    packet += struct.pack("<I", 96)               # 12  totalPacketLen
    packet += struct.pack("<I", 0x000A6844)       # 16  platform xWR6844
    packet += struct.pack("<I", 12)               # 20  frameNumber
    packet += struct.pack("<I", 0)                # 24  timeCpuCycles
    packet += struct.pack("<I", 1)                # 28  numDetectedObj
    packet += struct.pack("<I", 0)                # 32  numDetectedObjMinor
    packet += struct.pack("<I", 1)                # 36  numTLVs
    packet += struct.pack("<I", 0)                # 40  subFrameNumber
    packet = pad_to_32(packet + tlv)              # 44  TLV 1020 (36 bytes), padding to 96
    parser, frames = parse_one(packet)
    assert frames[0].frame_number == 12 and "xWR6844" in frames[0].demo
    np.testing.assert_allclose(frames[0].xyz, [[0.0, 5.0, 0.0]])
    assert frames[0].velocity.tolist() == [0.5]


# --- TI demos this driver does not read: named, skipped whole ------------------------------------


def test_people_counting_48_byte_header_is_named(caplog) -> None:
    tlv_value = struct.pack("<5f", 0.01, 0.01, 0.05, 0.0025, 0.04) + struct.pack("<bbhHH", 0, 1, 2, 3000, 50)
    packet = TI_MAGIC                             # 0   magic word
    packet += struct.pack("<I", 0x03020000)       # 8   version
    packet += struct.pack("<I", 96)               # 12  totalPacketLen
    packet += struct.pack("<I", 0x000A6843)       # 16  platform
    packet += struct.pack("<I", 77)               # 20  frameNumber
    packet += struct.pack("<I", 0)                # 24  subFrameNumber
    packet += struct.pack("<I", 100)              # 28  chirpMargin
    packet += struct.pack("<I", 40000)            # 32  frameMargin
    packet += struct.pack("<I", 800)              # 36  uartSentTime
    packet += struct.pack("<I", 900)              # 40  trackProcessTime
    packet += struct.pack("<H", 1)                # 44  numTLVs (u16)
    packet += struct.pack("<H", 0xBEEF)           # 46  checksum
    packet += struct.pack("<I", 6)                # 48  TLV type 6: point cloud
    packet += struct.pack("<I", 8 + len(tlv_value))  # 52 length, TLV header included
    packet = pad_to_32(packet + tlv_value)        # 56  value (28 bytes), padding to 96
    good = sdk_header(total=64, frame=4, num_obj=0, num_tlvs=0) + bytes(24)
    parser, frames = parse_one(packet + good)
    assert [f.frame_number for f in frames] == [4]
    assert parser.counters["unsupported_packets"] == 1 and parser.counters["bad_packets"] == 0
    assert "3D people-counting lab (48-byte header" in caplog.text and "guiMonitor" not in caplog.text


def test_people_counting_52_byte_header_is_named(caplog) -> None:
    packet = TI_MAGIC                             # 0   magic word
    packet += struct.pack("<I", 0x01000000)       # 8   version
    packet += struct.pack("<I", 0x000A1642)       # 12  platform
    packet += struct.pack("<I", 555)              # 16  timestamp
    packet += struct.pack("<I", 96)               # 20  totalPacketLen
    packet += struct.pack("<I", 78)               # 24  frameNumber
    packet += struct.pack("<I", 0)                # 28  subFrameNumber
    packet += struct.pack("<4I", 1, 2, 3, 4)      # 32  chirpMargin, frameMargin, uartSentTime, trackProcessTime
    packet += struct.pack("<H", 1)                # 48  numTLVs (u16)
    packet += struct.pack("<H", 0)                # 50  checksum
    packet += struct.pack("<I", 7)                # 52  TLV type 7: target list in this lab
    packet += struct.pack("<I", 8 + 24)           # 56  length, TLV header included
    packet = pad_to_32(packet + bytes(24))        # 60  value, padding to 96
    parser, frames = parse_one(packet)
    assert frames == [] and parser.counters["unsupported_packets"] == 1
    assert "2D people-counting lab (52-byte header" in caplog.text


def test_points_in_a_tlv_not_read_are_named_not_blamed_on_gui_monitor(caplog) -> None:
    body = struct.pack("<I", 301)                 # 40  TLV type 301: xWRL6432 point cloud
    body += struct.pack("<I", 20 + 10)            # 44  length: units + one 10-byte point
    body += bytes(30)                             # 48  value
    packet = pad_to_32(sdk_header(total=96, frame=2, num_obj=1, num_tlvs=1, version=0x05000000,
                                  platform=0x000A6432) + body)
    parser, frames = parse_one(packet)
    assert frames == [] and parser.counters["unsupported_packets"] == 1
    assert "TLV 301 (xWRL6432 point cloud)" in caplog.text and "guiMonitor" not in caplog.text


# --- Continental ARS548 detection list -----------------------------------------------------------


def ars548_detection(azimuth: float, flags: int, elevation: float, rng: float, rate: float, rcs: int) -> bytes:
    """One 44-byte detection record, big-endian."""
    record = struct.pack(">f", azimuth)           # +0  f_AzimuthAngle (rad)
    record += struct.pack(">f", 0.001)            # +4  f_AzimuthAngleSTD
    record += struct.pack(">B", flags)            # +8  u_InvalidFlags
    record += struct.pack(">f", elevation)        # +9  f_ElevationAngle (rad)
    record += struct.pack(">f", 0.002)            # +13 f_ElevationAngleSTD
    record += struct.pack(">f", rng)              # +17 f_Range (m)
    record += struct.pack(">f", 0.1)              # +21 f_RangeSTD
    record += struct.pack(">f", rate)             # +25 f_RangeRate (m/s)
    record += struct.pack(">f", 0.05)             # +29 f_RangeRateSTD
    record += struct.pack(">b", rcs)              # +33 s_RCS (dBsm)
    record += struct.pack(">H", 7)                # +34 u_MeasurementID
    record += struct.pack(">B", 90)               # +36 u_PositivePredictiveValue (%)
    record += struct.pack(">B", 4)                # +37 u_Classification
    record += struct.pack(">B", 0)                # +38 u_MultiTargetProbability (%)
    record += struct.pack(">H", 0)                # +39 u_ObjectID
    record += struct.pack(">B", 0)                # +41 u_AmbiguityFlag
    record += struct.pack(">H", 0)                # +42 u_SortIndex
    assert len(record) == 44
    return record


def test_ars548_datagram_keeps_std_invalid_detections_and_drops_invalid_ones() -> None:
    header = struct.pack(">H", 0x0064)            # 0   ServiceID
    header += struct.pack(">H", 336)              # 2   MethodID: DetectionList
    header += struct.pack(">I", 35328)            # 4   PayloadLength: the bytes after these 8
    header += struct.pack(">H", 0)                # 8   ClientID
    header += struct.pack(">H", 1)                # 10  SessionID
    header += struct.pack(">B", 1)                # 12  ProtocolVersion
    header += struct.pack(">B", 1)                # 13  InterfaceVersion
    header += struct.pack(">B", 2)                # 14  MessageType
    header += struct.pack(">B", 0)                # 15  ReturnCode
    header += struct.pack(">Q", 0)                # 16  CRC
    header += struct.pack(">I", 35312)            # 24  Length
    header += struct.pack(">I", 4242)             # 28  SQC
    header += struct.pack(">I", 0)                # 32  DataID
    header += struct.pack(">I", 250_000_000)      # 36  Timestamp_Nanoseconds
    header += struct.pack(">I", 1_700_000_000)    # 40  Timestamp_Seconds
    header += struct.pack(">B", 1)                # 44  Timestamp_SyncStatus: synchronised
    header += struct.pack(">I", 0)                # 45  EventDataQualifier
    header += struct.pack(">B", 0)                # 49  ExtendedQualifier
    header += struct.pack(">H", 0)                # 50  Origin_InvalidFlags
    header += struct.pack(">12f", *[0.0] * 12)    # 52  Origin position, orientation and their STDs
    header += struct.pack(">B", 0)                # 100 List_InvalidFlags
    assert len(header) == 101
    records = ars548_detection(0.2, 0x20, 0.05, 30.0, -1.25, -5)      # 101 elevation STD invalid: kept
    records += ars548_detection(0.0, 0x01, 0.0, 40.0, 0.0, 3)         # 145 range invalid: dropped
    records += ars548_detection(-0.1, 0xAA, 0.0, 55.5, 2.0, 10)       # 189 every STD invalid: kept
    records += ars548_detection(0.3, 0x40, 0.0, 12.0, 1.0, 0)         # 233 range rate invalid: dropped
    records += bytes(44 * (800 - 4))                                  # 277 unused records
    trailer = struct.pack(">f", -50.0)            # 35301 List_RadVelDomain_Min
    trailer += struct.pack(">f", 50.0)            # 35305 List_RadVelDomain_Max
    trailer += struct.pack(">I", 4)               # 35309 List_NumOfDetections
    trailer += struct.pack(">f", 0.0)             # 35313 Aln_AzimuthCorrection
    trailer += struct.pack(">f", 0.0)             # 35317 Aln_ElevationCorrection
    trailer += struct.pack(">B", 1)               # 35321 Aln_Status
    datagram = header + records + trailer + bytes(14)  # 35322 reserved to 35,336
    assert len(datagram) == 35336
    detections = ars548.parse_datagram(datagram)
    assert detections.range_m.tolist() == [30.0, 55.5]
    np.testing.assert_allclose(detections.azimuth_rad, [0.2, -0.1], rtol=1e-7)
    np.testing.assert_allclose(detections.elevation_rad, [0.05, 0.0], rtol=1e-7)
    assert detections.range_rate_mps.tolist() == [-1.25, 2.0] and detections.rcs_dbsm.tolist() == [-5.0, 10.0]
    assert (detections.invalid_detections, detections.std_invalid_detections, detections.bad_detections) == (2, 2, 0)
    assert (detections.sequence, detections.sync_status) == (4242, 1)
    assert detections.sensor_time_ns == 1_700_000_000_250_000_000
    out = detections.to_radar_points(0.0)  # azimuth positive to the left (assumed): WaterScenes X < 0
    assert out["x"][0] == pytest.approx(-30.0 * math.cos(0.05) * math.sin(0.2), rel=1e-6)
    assert out["azimuth"][0] == pytest.approx(-math.degrees(0.2), rel=1e-6)

"""The bridge's pure parts: link URLs, the signing key file and signature check, TIMESYNC, feed state
and its hysteresis, STATUSTEXT chunks, georeferencing."""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from edge_runtime.config import ConfigError, config_from_toml
from edge_runtime.mavlink.bridge import settings_from_config
from edge_runtime.mavlink.feed import (
    MAX_RECOVER_S, RECOVER_S, RELAPSE_FORGOTTEN_S, FeedState, Hysteresis, feed_state, statustext_chunks,
)
from edge_runtime.interfaces.pose import PoseRecord, body_to_latlon, georeference_detections
from edge_runtime.mavlink.link import mavlink, parse_link_url
from edge_runtime.mavlink.signing import SignatureCheck, SigningKeyError, read_signing_key
from edge_runtime.mavlink.timesync import TimeSync
from edge_runtime.interfaces.messages import (
    FREE, Detection, DetectionsMsg, GridMsg, PerceptionFrame, TimeStamp, VesselPose, decode_detections,
    encode_detections,
)


@pytest.mark.parametrize(
    "url,kind,device,baud",
    [
        ("udpout:127.0.0.1:14550", "udpout", "udpout:127.0.0.1:14550", 115200),
        ("udpin:0.0.0.0:14550", "udpin", "udpin:0.0.0.0:14550", 115200),
        ("tcp:192.168.1.2:5760", "tcp", "tcp:192.168.1.2:5760", 115200),
        ("/dev/ttyUSB0,921600", "serial", "/dev/ttyUSB0", 921600),
        ("/dev/serial/by-id/usb-ArduPilot", "serial", "/dev/serial/by-id/usb-ArduPilot", 115200),
    ],
)
def test_link_urls_in_pymavlink_form(url: str, kind: str, device: str, baud: int) -> None:
    link = parse_link_url(url)
    assert (link.kind, link.device, link.baud) == (kind, device, baud)


@pytest.mark.parametrize("url", ["udp:127.0.0.1", "tcp:host:70000", "/dev/ttyUSB0,fast", "ttyUSB0", ""])
def test_bad_link_urls_name_the_field_and_the_forms(url: str) -> None:
    with pytest.raises(ValueError, match=r"mavlink\.url.*udpout:HOST:PORT"):
        parse_link_url(url)


def test_signing_key_raw_or_hex(tmp_path: Path) -> None:
    raw, hexed = tmp_path / "raw.key", tmp_path / "hex.key"
    raw.write_bytes(bytes(range(32)))
    hexed.write_text(bytes(range(32)).hex().upper() + "\n")
    for path in (raw, hexed):
        path.chmod(0o600)
        assert read_signing_key(path) == bytes(range(32))


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o644, 0o660])
def test_signing_key_readable_by_others_is_refused_with_chmod_600(tmp_path: Path, mode: int) -> None:
    path = tmp_path / "signing.key"
    path.write_bytes(bytes(32))
    path.chmod(mode)
    with pytest.raises(SigningKeyError, match=rf"mode {mode:04o}.*chmod 600 {path}"):
        read_signing_key(path)


@pytest.mark.parametrize("content,words", [(b"short", "holds 5 bytes"), (b"zz" * 32, "holds 64 bytes")])
def test_signing_key_of_the_wrong_size_says_how_to_make_one(tmp_path: Path, content: bytes, words: str) -> None:
    path = tmp_path / "signing.key"
    path.write_bytes(content)
    path.chmod(0o600)
    with pytest.raises(SigningKeyError, match=rf"{words}.*head -c 32 /dev/urandom"):
        read_signing_key(path)


def test_missing_signing_key_names_the_field(tmp_path: Path) -> None:
    with pytest.raises(SigningKeyError, match=r"mavlink\.signing_key_file.*no such file"):
        read_signing_key(tmp_path / "nope.key")


def test_settings_resolve_the_camera_hfov_and_refuse_bad_layouts() -> None:
    settings = settings_from_config(config_from_toml('[camera]\nhfov_deg = 64.0\n[mavlink]\nhfov_deg = 0.0\n'))
    assert settings.layout.hfov_deg == 64.0 and settings.signing_key is None
    assert settings.link.kind == "udpout"
    with pytest.raises(ValueError, match=r"vessel\.toml: \[mavlink\]: need 0 <= min_distance_m < max_distance_m"):
        settings_from_config(config_from_toml("[mavlink]\nmin_distance_m = 50.0\nmax_distance_m = 40.0\n",
                                              "vessel.toml"))


def test_timesync_keeps_the_fastest_round_trip() -> None:
    sync = TimeSync()
    assert not sync.synced and sync.to_autopilot_ns(5) is None
    offset = 3_000_000_000
    slow = sync.request(1_000_000)
    fast = sync.request(2_000_000)
    # slow: 40 ms round trip, answered asymmetrically (+10 ms error); fast: 2 ms, exact
    assert sync.answer(slow + 30_000_000 + offset, slow, slow + 40_000_000)
    assert sync.answer(fast + 1_000_000 + offset, fast, fast + 2_000_000)
    assert sync.offset_ns == offset and sync.rtt_ns == 2_000_000
    assert sync.to_autopilot_ns(10) == 10 + offset
    assert not sync.answer(123, 999, 1000)  # not a request of ours
    late = sync.request(10_000_000)
    assert not sync.answer(late + offset, late, late + 2_000_000_000)  # too slow to mean anything


def frame(mono_ns: int, degraded: list[str]) -> PerceptionFrame:
    stamp = TimeStamp(mono_ns, 0)
    grid = GridMsg(0, stamp, 0.5, 0.0, 1.0, -0.5, 0.5, np.full((2, 2), FREE, np.uint8))
    return PerceptionFrame(DetectionsMsg(0, stamp, 0, [], {}, degraded), grid)


def test_feed_state_and_what_the_autopilot_is_told() -> None:
    now = 10_000_000_000
    assert feed_state(None, now, 300).system_status == mavlink.MAV_STATE_BOOT
    ok = feed_state(frame(now - 100_000_000, []), now, 300)
    assert ok == FeedState("ok") and ok.system_status == mavlink.MAV_STATE_ACTIVE
    degraded = feed_state(frame(now - 100_000_000, ["radar_lost"]), now, 300)
    assert degraded.level == "degraded" and degraded.system_status == mavlink.MAV_STATE_CRITICAL
    assert degraded.statustext() == (mavlink.MAV_SEVERITY_WARNING, "usv-edge: degraded: radar_lost")
    stale = feed_state(frame(now - 301_000_000, []), now, 300)
    assert stale.level == "stale" and stale.system_status == mavlink.MAV_STATE_CRITICAL
    assert stale == feed_state(frame(now - 900_000_000, []), now, 300), "one stale state, whatever the age"
    severity, text = stale.statustext()
    assert severity == mavlink.MAV_SEVERITY_CRITICAL and "feed stopped" in text and len(text) <= 50


def test_body_points_to_latitude_and_longitude() -> None:
    north = PoseRecord(0, lat_deg=52.0, lon_deg=4.0, heading_deg=0.0)
    lat, lon = body_to_latlon(north, 100.0, 0.0)  # 100 m ahead, heading north
    assert (lat - 52.0) * 111_320 == pytest.approx(100.0, rel=0.01) and lon == pytest.approx(4.0)
    east = PoseRecord(0, lat_deg=52.0, lon_deg=4.0, heading_deg=90.0)
    lat, lon = body_to_latlon(east, 0.0, -50.0)  # 50 m to port while heading east = 50 m north
    assert (lat - 52.0) * 111_320 == pytest.approx(50.0, rel=0.01)
    assert lon == pytest.approx(4.0, abs=1e-9)
    assert body_to_latlon(PoseRecord(0, lat_deg=52.0, lon_deg=4.0), 1.0, 0.0) is None  # no heading


def test_georeferenced_detections_keep_the_schema_and_add_the_pose() -> None:
    ranged = Detection(4, "boat", 0.8, (1, 2, 3, 4), 20.0, 0.0, None, None, (20.0, 0.0), "water_plane")
    unranged = Detection(3, "ship", 0.7, (1, 2, 3, 4))
    payload = encode_detections(DetectionsMsg(5, TimeStamp(1, 2), 5, [], {"total": 9.0}, [], [ranged, unranged]))
    pose = PoseRecord(1_000, lat_deg=52.0, lon_deg=4.0, alt_m=0.5, heading_deg=0.0)
    enriched = georeference_detections(payload, pose, now_ns=2_000)
    message = json.loads(enriched)
    assert message["vessel_pose"]["lat_deg"] == 52.0 and "mono_ns" not in message["vessel_pose"]
    first, second = message["detections"]
    assert (first["lat"] - 52.0) * 111_320 == pytest.approx(20.0, rel=0.01) and first["lon"] == pytest.approx(4.0)
    assert second["lat"] is None and second["lon"] is None
    typed = decode_detections(enriched)  # the typed decoder reads the additions ...
    assert typed.vessel_pose == VesselPose(lat_deg=52.0, lon_deg=4.0, alt_m=0.5, heading_deg=0.0)
    assert (typed.detections[0].lat, typed.detections[0].lon) == (first["lat"], first["lon"])
    assert typed.detections[1].lat is None and typed.detections[1].lon is None
    stripped = replace(typed, vessel_pose=None, detections=[replace(d, lat=None, lon=None) for d in typed.detections])
    assert stripped == decode_detections(payload)  # ... and everything else is the message as it was
    stale = json.loads(georeference_detections(payload, pose, now_ns=1_000 + 3_000_000_000))
    assert stale["vessel_pose"] is None and stale["detections"][0]["lat"] is None
    assert math.isclose(json.loads(georeference_detections(payload, None, 0))["detections"][0]["range_m"], 20.0)


def signed_packet(key: bytes | None, timestamp: int, lat_deg: float = 52.0, system: int = 1) -> bytes:
    """A GLOBAL_POSITION_INT from ``system`` component 1, link 0, signed with ``key`` at ``timestamp``
    (unsigned when ``key`` is None)."""
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=1)
    if key is not None:
        mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.timestamp = key, True, timestamp
    return mav.global_position_int_encode(0, int(lat_deg * 1e7), 0, 0, 0, 0, 0, 0, 0).pack(mav)


def receiver(key: bytes) -> tuple[mavlink.MAVLink, SignatureCheck]:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=196)
    mav.robust_parsing = True
    mav.signing.secret_key = key
    check = SignatureCheck(key)
    check.install(mav)
    return mav, check


def test_a_forged_packet_with_the_largest_timestamp_cannot_lock_out_the_autopilot() -> None:
    key, wrong = bytes(range(32)), bytes(32)
    mav, check = receiver(key)
    now = 500_000_000_000  # about 2016 in the 10 us units since 2015
    assert mav.parse_char(signed_packet(key, now)).get_type() == "GLOBAL_POSITION_INT"
    forged = mav.parse_char(signed_packet(wrong, 2**48 - 1, lat_deg=10.0))  # the attack: one bad signature
    assert forged.get_type() == "BAD_DATA" and forged.reason == "Invalid signature"
    later = mav.parse_char(signed_packet(key, now + 100, lat_deg=53.0))
    assert later.get_type() == "GLOBAL_POSITION_INT" and later.lat == 530_000_000, "the autopilot is still heard"
    assert (check.verified, check.bad_signature, check.replayed) == (2, 1, 0)
    assert mav.signing.timestamp < 2**48 - 1, "a forged timestamp never becomes the one we send with"


def test_genuine_replays_and_old_new_streams_are_refused() -> None:
    key = bytes(range(32))
    mav, check = receiver(key)
    packet = signed_packet(key, 10_000_000)
    assert mav.parse_char(packet).get_type() == "GLOBAL_POSITION_INT"
    assert mav.parse_char(packet).get_type() == "BAD_DATA", "the same packet again is a replay"
    # a stream never seen before may start at most 60 s behind the newest timestamp we know
    assert mav.parse_char(signed_packet(key, 10_000_000 - 6_000_001, system=2)).get_type() == "BAD_DATA"
    assert mav.parse_char(signed_packet(key, 10_000_000 - 5_000_000, system=3)).get_type() == "GLOBAL_POSITION_INT"
    assert (check.verified, check.replayed) == (2, 2)
    unsigned = mav.parse_char(signed_packet(None, 0, system=4))  # an autopilot without signing
    assert unsigned.get_type() == "BAD_DATA" and unsigned.reason == "Invalid signature", "counted like a bad one"


def alternating(hysteresis: Hysteresis, seconds: float, step_s: float, pattern) -> list[tuple[float, FeedState]]:
    """Feed ``pattern(i)`` every ``step_s``; the reported changes with their times."""
    changes = []
    for i in range(round(seconds / step_s)):
        if hysteresis.update(pattern(i), i * step_s):
            changes.append((i * step_s, hysteresis.reported))
    return changes


def test_hysteresis_reports_a_flapping_feed_as_one_steady_stale() -> None:
    ok, stale = FeedState("ok"), FeedState("stale", "frames over 450 ms old")
    # latency near the bound: fresh for 100 ms, stale for 50 ms, for a minute
    changes = alternating(Hysteresis(), 60.0, 0.05, lambda i: stale if i % 3 == 2 else ok)
    assert [state for _, state in changes] == [ok, stale], "one ok, then one stale for the whole minute"
    # stale for one frame interval every P seconds, for ten minutes: the hold doubles with each relapse,
    # so a relapse faster than the hold keeps it stale, and at most one pair of changes per 30 s remains
    for period_s in (2.5, 10.0, 31.0, 45.0):
        every = round(period_s / 0.05)
        changes = alternating(Hysteresis(), 600.0, 0.05, lambda i: stale if i % every == every - 1 else ok)
        late = [t for t, _ in changes if t >= 180.0]
        assert len(late) <= 420 / period_s * 2 + 1 and len(late) <= 420 / MAX_RECOVER_S * 2 + 1, (period_s, late)
        if period_s < MAX_RECOVER_S:
            assert not late and changes[-1][1] == stale, "relapsing faster than the hold: one steady stale"


def test_hysteresis_forgets_relapses_after_a_long_good_run() -> None:
    ok, stale = FeedState("ok"), FeedState("stale", "x")
    hysteresis = Hysteresis()
    hysteresis.update(ok, 0.0)
    now = 0.0
    for relapse in range(3):  # stale for an instant, then ok until reported ok again
        now += 1.0
        assert hysteresis.update(stale, now) and hysteresis.hold_s == RECOVER_S * 2 ** relapse
        while not hysteresis.update(ok, now):
            now += 0.05
    assert hysteresis.update(stale, now + 1.0) and hysteresis.hold_s == 8 * RECOVER_S
    assert not hysteresis.update(ok, now + 1.05) and hysteresis.update(ok, now + 1.05 + 8 * RECOVER_S)
    assert hysteresis.update(stale, now + 2.0 + 8 * RECOVER_S + RELAPSE_FORGOTTEN_S)
    assert hysteresis.hold_s == RECOVER_S, "a minute of ok forgets the relapses before it"


def test_hysteresis_worse_at_once_better_after_the_hold() -> None:
    hysteresis = Hysteresis(hold_s=2.0)
    assert hysteresis.update(FeedState("ok"), 0.0), "leaving 'waiting' needs no hold"
    assert hysteresis.update(FeedState("degraded", "radar_lost"), 1.0)
    assert hysteresis.update(FeedState("stale", "x"), 1.5), "worse: at once"
    assert not hysteresis.update(FeedState("degraded", "radar_lost"), 2.0)
    assert not hysteresis.update(FeedState("ok"), 3.9)
    assert hysteresis.update(FeedState("ok"), 4.0) and hysteresis.reported == FeedState("ok")
    assert hysteresis.update(FeedState("degraded", "radar_lost"), 4.1)
    assert not hysteresis.update(FeedState("degraded", "camera_lost"), 4.2), "another reason waits like a recovery"


@pytest.mark.parametrize("length", [0, 49, 50, 51, 100, 137])
def test_statustext_fits_one_field_or_goes_in_mavlink2_chunks(length: int) -> None:
    text = "".join(chr(ord("a") + i % 26) for i in range(length))
    chunks = statustext_chunks(text, 7)
    assert all(len(chunk) <= 50 for _, _, chunk in chunks)
    assert b"".join(chunk for _, _, chunk in chunks) == text.encode()
    if length <= 50:
        assert chunks == [(0, 0, text.encode())]
    else:
        assert [(i, s) for i, s, _ in chunks] == [(7, n) for n in range(len(chunks))]
        assert len(chunks[-1][2]) < 50, "the last chunk is short (its NUL ends the text)"


@pytest.mark.parametrize("field", ["autopilot_system", "autopilot_component"])
@pytest.mark.parametrize("value", [0, 256])
def test_autopilot_ids_are_mavlink_ids(field: str, value: int) -> None:
    assert config_from_toml("").mavlink.autopilot_system == 1 and config_from_toml("").mavlink.autopilot_component == 1
    with pytest.raises(ConfigError, match=rf"vessel\.toml: mavlink\.{field}: expected an integer from 1 to 255"):
        config_from_toml(f"[mavlink]\n{field} = {value}\n", "vessel.toml")


def test_the_documented_key_command_makes_the_key_mavproxy_derives_from_the_passphrase(tmp_path: Path) -> None:
    """docs/vessel-install.md's key file line, run: the file holds SHA-256(passphrase), the key
    MAVProxy's `signing setup PASSPHRASE` gives the autopilot."""
    docs = (Path(__file__).resolve().parents[1] / "docs/vessel-install.md").read_text()
    line = next(line for line in docs.splitlines() if "sha256sum" in line)
    key = tmp_path / "signing.key"
    key.touch(0o600)
    command = line.replace("sudo tee /etc/usv-edge/mavlink-signing.key", f"tee {key}")
    assert command != line
    subprocess.run(["bash", "-c", command], env={"PASSPHRASE": "correct horse", "PATH": os.environ["PATH"]},
                   check=True, timeout=30)
    assert read_signing_key(key) == hashlib.sha256(b"correct horse").digest()

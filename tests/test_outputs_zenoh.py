"""The publisher process over real zenoh on loopback: what the perception ring holds goes out
byte for byte with the documented encodings (the detections with the vessel's pose and lat/lon
once the bridge's vessel ring has one), a preview, status, a liveliness token that vanishes on
stop, the info queryable; a damaged record is counted and skipped. This test writes the rings
and health a perception process would (real rings, real HealthReporter)."""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh
from helpers import free_port, running_publisher, specs, subscriber_session, wait_until

from edge_runtime import topics
from edge_runtime.interfaces.health import HealthRecord
from edge_runtime.interfaces.pose import PoseRecord
from edge_runtime.interfaces.messages import (
    DetectionsMsg, TimeStamp, VesselPose, decode_detections, decode_grid, decode_info, decode_status,
)
from edge_runtime.outputs.publisher import build_status
from edge_runtime.runtime.health import read_health
from edge_runtime.runtime import streams
from edge_runtime.runtime.stamps import Stamp


def test_publisher_serves_every_topic_over_zenoh(model_path: Path) -> None:
    with running_publisher(model_path) as (pub, supervisor), subscriber_session(pub.port) as session:
        samples = session.declare_subscriber(f"{pub.prefix}/**")
        tokens = session.liveliness().declare_subscriber(f"{pub.prefix}/alive", history=True)
        got: dict[str, list] = {t.suffix: [] for t in topics.TOPICS}

        def drain() -> None:
            while (sample := samples.try_recv()) is not None:
                got[str(sample.key_expr).rsplit("/", 1)[-1]].append((str(sample.encoding), sample.payload.to_bytes()))

        def garbage_counted() -> bool:  # a status taken after the publisher skipped the damaged record
            return bool(got["status"]) and "bad_perception_records" in decode_status(
                got["status"][-1][1]).components["publisher"].counters

        deadline = time.monotonic() + 90
        garbage_sent = False
        while time.monotonic() < deadline and not (len(got["detections"]) >= 5 and got["preview"]
                                                   and len(got["status"]) >= 2 and garbage_counted()):
            pub.write(degraded=["radar_lost"] if pub.seq % 2 else None)
            if got["detections"] and not garbage_sent:
                pub.write_garbage()
                garbage_sent = True
            time.sleep(0.05)
            drain()
        assert len(got["detections"]) >= 5, {k: len(v) for k, v in got.items()}

        # detections and grid: the ring's bytes unchanged, the table's encodings, in order
        encoding = topics.TOPIC_BY_SUFFIX["detections"].encoding
        seqs = []
        for sample_encoding, payload in got["detections"]:
            assert sample_encoding == encoding
            msg = decode_detections(payload)
            assert payload == pub.written[msg.seq]
            seqs.append(msg.seq)
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        grid_encoding, grid_payload = got["drivable_grid"][-1]
        assert grid_encoding == topics.TOPIC_BY_SUFFIX["drivable_grid"].encoding
        grid = decode_grid(grid_payload)
        assert grid.cells[:, grid.seq % 200].tolist() == [2] * 200 and grid.counts()["occupied"] == 200

        # preview: a JPEG at the configured width, the box drawn in
        jpeg_encoding, jpeg = got["preview"][-1]
        assert jpeg_encoding == "image/jpeg"
        image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == (180, 320, 3)
        assert np.abs(image.astype(int) - (90, 80, 60)).max(axis=2).max() > 60  # drawn overlays

        # status: every component of the table, the stand-in perception's rates, its reasons
        status = decode_status(got["status"][-1][1])
        assert status.vessel == "test-vessel" and set(status.components) >= {"perception", "publisher", "sensors"}
        assert status.components["publisher"].state == "ok"
        assert status.components["sensors"].state == "starting"  # nobody plays the drivers here
        assert status.components["perception"].rates_hz["frames"] > 0
        assert status.health == "degraded" and any(r.startswith("sensors: starting") for r in status.degraded)
        assert status.components["publisher"].counters.get("bad_perception_records") == 1

        # info: the configuration and the model's metadata
        replies = list(session.get(f"{pub.prefix}/info", timeout=5.0))
        info = decode_info(replies[0].ok.payload.to_bytes())
        assert info.vessel == "test-vessel"
        assert info.config["zenoh"]["listen"] == [f"tcp/127.0.0.1:{pub.port}"]
        assert info.model["model_name"] == "asy-vrnet-nano" and info.model["input_size"] == [256, 256]

        # liveliness: present while running, gone once stopped
        alive = wait_until(lambda: tokens.try_recv(), 10, "the liveliness token")
        assert alive.kind == zenoh.SampleKind.PUT and str(alive.key_expr) == f"{pub.prefix}/alive"
        supervisor.stop()
        gone = wait_until(lambda: tokens.try_recv(), 10, "the liveliness token to vanish")
        assert gone.kind == zenoh.SampleKind.DELETE


def test_detections_go_out_with_the_vessel_pose_and_latitude_longitude(model_path: Path) -> None:
    """The bridge's pose (written into the vessel ring as the bridge writes it) reaches the published
    detections: null while there is none, then the pose and each positioned detection's lat/lon."""
    with running_publisher(model_path) as (pub, _), subscriber_session(pub.port) as session:
        samples = session.declare_subscriber(f"{pub.prefix}/detections")

        def published(until: Callable[[DetectionsMsg], bool], what: str, each: Callable[[], None] = lambda: None):
            def write_and_receive() -> DetectionsMsg | None:
                each()
                pub.write()
                while (sample := samples.try_recv()) is not None:
                    if until(msg := decode_detections(sample.payload.to_bytes())):
                        return msg
                return None
            return wait_until(write_and_receive, 90, what)

        without = published(lambda msg: True, "detections without a vessel ring")
        assert without.vessel_pose is None and (without.detections[0].lat, without.detections[0].lon) == (None, None)

        vessel = streams.open_writer(streams.VESSEL, pub.instance)  # the bridge starts
        heading_east = PoseRecord(0, lat_deg=52.0, lon_deg=4.0, alt_m=0.4, heading_deg=90.0, autopilot_system=1)
        pose_seq = itertools.count()

        def write_fresh_pose() -> None:  # as the bridge does while the autopilot talks
            stamp = Stamp.now(next(pose_seq))
            vessel.write(replace(heading_east, mono_ns=stamp.mono_ns).to_json(), stamp)

        try:
            placed = published(lambda msg: msg.vessel_pose is not None, "detections with the pose", write_fresh_pose)
        finally:
            vessel.close()
        assert placed.vessel_pose == VesselPose(lat_deg=52.0, lon_deg=4.0, alt_m=0.4, heading_deg=90.0,
                                                autopilot_system=1)
        boat = placed.detections[0]
        assert boat.position_body_m == (31.33, -3.29)  # heading east: 31.33 m east, 3.29 m (to port) north
        assert (boat.lat - 52.0) * 111_320 == pytest.approx(3.29, rel=0.01)
        assert (boat.lon - 4.0) * 111_320 * math.cos(math.radians(52.0)) == pytest.approx(31.33, rel=0.01)


def test_status_folds_component_health_into_one_verdict() -> None:
    table = specs("sensors", "perception", "publisher", "mavlink")
    ok = HealthRecord("component", "ok", "", 1, counters={"dropped_camera": 2, "skipped_camera": 0},
                      latency_ms={"inference": {"p50": 30.0, "p99": 40.0}}, cpu_percent=50.0, rss_mb=100.0, age_s=0.1)
    fresh = DetectionsMsg(0, TimeStamp(0, 0), 0, [], {}, ["radar_lost"], [])
    records = {"sensors": ok, "perception": ok, "publisher": ok}
    status = build_status(1, "v", records, table, fresh, 0.2)
    assert status.health == "degraded" and status.degraded == ["radar_lost"]
    assert status.lost == {"sensors.dropped_camera": 2, "perception.dropped_camera": 2, "publisher.dropped_camera": 2}
    assert status.skipped == {}  # zero counts are left out
    records["perception"] = replace(ok, counters={"skipped_camera": 30})
    assert build_status(1, "v", records, table, fresh, 0.2).skipped == {"perception.skipped_camera": 30}
    assert build_status(1, "v", records, table, DetectionsMsg(0, TimeStamp(0, 0), 0, [1], {}, [], []), 0.2).health == "ok"
    records["perception"] = replace(ok, state="failed", reason="no heartbeat for 6.0 s")
    failed = build_status(2, "v", records, table, fresh, 7.0)
    assert failed.health == "failed"
    assert "perception: failed (no heartbeat for 6.0 s)" in failed.degraded
    assert "perception: no output for 7.0 s" in failed.degraded
    records["perception"] = ok
    records["mavlink"] = replace(ok, state="failed", reason="serial port gone")  # not critical
    assert build_status(3, "v", records, table, None, None).health == "degraded"
    assert json.loads(json.dumps(read_health("nobody", ["x"]))) == {"x": None}


SHM_PROBE = """
import sys, time
import zenoh
from edge_runtime.config import ZenohConfig
from edge_runtime.outputs.zenoh_session import open_session, zenoh_config

shared_memory, port = sys.argv[1] == "on", int(sys.argv[2])
section = ZenohConfig("peer", (f"tcp/127.0.0.1:{port}",), (), False, shared_memory, "")
received = []
with open_session(section) as publisher_side:
    subscriber_side = zenoh.open(zenoh_config("peer", (), (f"tcp/127.0.0.1:{port}",), False, shared_memory))
    subscriber = subscriber_side.declare_subscriber("probe/grid", lambda sample: received.append(1))
    publisher = publisher_side.declare_publisher("probe/grid")
    deadline = time.monotonic() + 20
    while len(received) < 20 and time.monotonic() < deadline:
        publisher.put(bytes(64 * 1024))  # a drivable grid's size class, far over zenoh's 3 KiB threshold
        time.sleep(0.02)
    mapped = {}
    for line in open("/proc/self/maps"):
        if line.rstrip().endswith(".zenoh"):
            start, end = (int(v, 16) for v in line.split()[0].split("-"))
            mapped[line.split()[-1]] = mapped.get(line.split()[-1], 0) + end - start
    subscriber.undeclare()
    publisher.undeclare()
    subscriber_side.close()
print(len(received), max(mapped.values(), default=0))
"""


@pytest.mark.parametrize("shared_memory", [False, True])
def test_zenoh_shared_memory_pool_only_when_configured(shared_memory: bool) -> None:
    """Off (the default), large messages to a subscriber on this machine go without zenoh's 16 MiB
    shared-memory pool (the RSS step the pipeline benchmark saw); on, the pool is mapped. Each case
    in its own process: the pool outlives a session."""
    result = subprocess.run([sys.executable, "-c", SHM_PROBE, "on" if shared_memory else "off", str(free_port())],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    received, largest_segment = (int(v) for v in result.stdout.split())
    assert received >= 20
    if shared_memory:
        assert largest_segment >= 16 * 1024 * 1024
    else:
        assert largest_segment < 4 * 1024 * 1024

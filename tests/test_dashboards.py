"""The dashboard and recorder as the runtime runs them: the embedded default (the synthetic world,
the bundled model) with [dashboard] and [recorder] switched on at free loopback ports, the
autopilot's pose played into the vessel ring as the MAVLink bridge writes it.

- a real headless Chromium loads the crew page, and the detections it shows are the ones zenoh
  carried in the same seconds (a screenshot is kept as the test's artefact);
- a client speaking the Foxglove WebSocket protocol subscribes to every advertised channel and
  decodes what arrives with the advertised schemas;
- the recording decodes channel by channel with the mcap reader, and its outputs are the ones
  zenoh carried; `usv-edge replay` runs it through the pipeline again and agrees with it.
"""

from __future__ import annotations

import asyncio
import base64
import dataclasses
import itertools
import json
import re
import struct
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh
from helpers import free_port, new_instance, wait_until
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory

from edge_runtime.config import config_from_toml
from edge_runtime.interfaces.messages import DetectionsMsg, decode_detections
from edge_runtime.interfaces.pose import PoseRecord
from edge_runtime.outputs.zenoh_session import zenoh_config
from edge_runtime.recording.reader import Recording, radar_points
from edge_runtime.runtime import streams
from edge_runtime.runtime.shm import unlink_instance
from edge_runtime.runtime.stamps import Stamp
from edge_runtime.runtime.supervisor import Supervisor

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]
POSE = PoseRecord(0, lat_deg=52.0, lon_deg=4.0, alt_m=0.4, heading_deg=90.0, autopilot_system=1)


@dataclasses.dataclass
class Voyage:
    supervisor: Supervisor
    instance: str
    config: object
    out: Path
    web: str
    foxglove_port: int
    lock: threading.Lock = dataclasses.field(default_factory=threading.Lock)
    seen: dict[int, tuple[DetectionsMsg, float]] = dataclasses.field(default_factory=dict)  # seq -> (msg, arrival)
    running: threading.Event = dataclasses.field(default_factory=threading.Event)
    threads: list[threading.Thread] = dataclasses.field(default_factory=list)
    stopped: bool = False

    def on_detections(self, sample: zenoh.Sample) -> None:
        message = decode_detections(sample.payload.to_bytes())
        with self.lock:
            self.seen[message.seq] = (message, time.time())

    def start(self, *loops) -> None:
        """Run each ``loop()`` every 0.1 s in its own thread until ``stop``."""
        self.running.set()
        self.supervisor.start()

        def repeat(loop) -> None:
            while self.running.is_set():
                loop()
                time.sleep(0.1)

        self.threads = [threading.Thread(target=repeat, args=(loop,), daemon=True) for loop in loops]
        for thread in self.threads:
            thread.start()

    def stop(self) -> None:
        if not self.stopped:
            self.stopped = True
            self.running.clear()
            for thread in self.threads:
                thread.join(10)
            self.supervisor.stop()


def get_json(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=5) as response:
        return json.loads(response.read())


@pytest.fixture(scope="module")
def voyage(tmp_path_factory: pytest.TempPathFactory):
    port, web, fox = free_port(), free_port(), free_port()
    out = tmp_path_factory.mktemp("voyage")
    config = config_from_toml(f"""
[zenoh]
listen = ["tcp/127.0.0.1:{port}"]
[perception]
conf_threshold = 0.1    # the demo model is sure of few boxes: show the page some
[mavlink]
enabled = false         # the test plays the bridge's pose instead
[dashboard]
enabled = true
foxglove_port = {fox}
web_port = {web}
[recorder]
enabled = true
out = "{out}"
camera_hz = 5.0
min_free_mb = 0
flush_s = 0.5
[supervisor]
startup_timeout_s = 120.0
""", "voyage.toml")
    instance = new_instance()
    supervisor = Supervisor(config, instance)
    voyage = Voyage(supervisor, instance, config, out, f"http://127.0.0.1:{web}/", fox)
    vessel = streams.open_writer(streams.VESSEL, instance)
    pose_seq = itertools.count()

    def play_pose() -> None:  # as the bridge does while the autopilot talks
        stamp = Stamp.now(next(pose_seq))
        vessel.write(dataclasses.replace(POSE, mono_ns=stamp.mono_ns).to_json(), stamp)

    session = zenoh.open(zenoh_config("peer", connect=[f"tcp/127.0.0.1:{port}"]))
    subscriber = session.declare_subscriber(f"{config.zenoh.prefix}/detections", voyage.on_detections)
    try:
        voyage.start(supervisor.poll, play_pose)  # the supervisor's own loop, as `usv-edge run` runs it

        def boxes_on_the_page() -> bool:
            try:
                state = get_json(voyage.web + "state.json")
            except OSError:
                return False
            return bool(state["detections"] and state["detections"]["detections"] and state["status"])

        wait_until(boxes_on_the_page, 180, "the crew page showing detections", step_s=0.5)
        yield voyage
    finally:
        subscriber.undeclare()
        session.close()
        voyage.stop()
        vessel.close()
        unlink_instance(instance)


def chromium(*args: str) -> subprocess.CompletedProcess:
    with tempfile.TemporaryDirectory() as profile:
        return subprocess.run([str(CHROMIUM), *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
                              capture_output=True, text=True, timeout=120)


def test_the_crew_page_in_chromium_shows_what_zenoh_carried(voyage: Voyage, tmp_path: Path) -> None:
    if not CHROMIUM.exists():
        pytest.skip("/usr/bin/chromium is missing: `make test` installs it (apt-get install chromium) where it "
                    "runs as root; elsewhere install Debian's chromium package to run this test")
    started = time.time()
    result = chromium("--virtual-time-budget=4000", "--dump-dom", voyage.web)
    ended = time.time()
    assert result.returncode == 0, result.stderr[-2000:]
    dom = result.stdout
    health = re.search(r'id="health"[^>]*data-health="([a-z]+)"', dom)
    assert health and health.group(1) in ("ok", "degraded"), dom[:2000]  # fresh data: never "no data"
    seq = int(re.search(r'<table id="detections" data-seq="(\d+)"', dom).group(1))
    rows = re.findall(r'<tr class="detection" data-cls="([^"]+)" data-score="([^"]+)" data-range="([^"]*)"', dom)
    with voyage.lock:
        message, arrival = voyage.seen[seq]  # a message zenoh carried ...
    assert started - 5 <= arrival <= ended + 1  # ... in the same seconds the page was loaded
    expected = [(d.class_name, f"{d.score:.2f}", "" if d.range_m is None else f"{d.range_m:.1f}")
                for d in message.detections]
    assert rows == expected

    shot = tmp_path / "crew-page.png"
    result = chromium("--virtual-time-budget=4000", "--window-size=1280,900", f"--screenshot={shot}", voyage.web)
    assert result.returncode == 0 and shot.stat().st_size > 20_000, result.stderr[-2000:]
    image = cv2.imread(str(shot))
    assert image.shape[:2] == (900, 1280) and image.std() > 20  # drawn, not a blank page
    print(f"crew page screenshot: {shot}")


def decoder_for(channel: dict):
    if channel["encoding"] == "json":
        return json.loads
    assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf", channel
    schema = Schema(id=channel["id"], name=channel["schemaName"], encoding="protobuf",
                    data=base64.b64decode(channel["schema"]))
    return DecoderFactory().decoder_for("protobuf", schema)


async def foxglove_client(port: int, timeout_s: float) -> tuple[list[dict], dict[str, list]]:
    """Subscribe to every advertised channel; decode what arrives until each has sent something."""
    import websockets

    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                  max_size=None) as socket:
        channels: dict[int, dict] = {}
        decoded: dict[str, list] = {}
        subscriptions: dict[int, dict] = {}
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                frame = await asyncio.wait_for(socket.recv(), timeout=1.0)
            except asyncio.TimeoutError:
                continue
            if isinstance(frame, str):
                op = json.loads(frame)
                if op["op"] == "advertise":
                    new = [c for c in op["channels"] if c["id"] not in channels]
                    for channel in new:
                        channels[channel["id"]] = channel
                        subscriptions[channel["id"]] = channel  # subscription id = channel id
                    await socket.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": c["id"], "channelId": c["id"]} for c in new]}))
                continue
            assert frame[0] == 0x01, f"unexpected binary opcode {frame[0]}"  # message data
            subscription, log_time = struct.unpack_from("<IQ", frame, 1)
            channel = subscriptions[subscription]
            message = decoder_for(channel)(frame[13:])
            decoded.setdefault(channel["topic"], []).append((log_time, message))
            if channels and all(c["topic"] in decoded for c in channels.values()):
                break
    return list(channels.values()), decoded


def test_a_foxglove_client_decodes_every_advertised_channel(voyage: Voyage) -> None:
    channels, decoded = asyncio.run(foxglove_client(voyage.foxglove_port, 60))
    topics = {c["topic"] for c in channels}
    assert topics == {"/camera/image", "/camera/annotations", "/obstacles", "/drivable_grid", "/tf", "/vessel/fix",
                      "/obstacles/fix", "/status", "/log"}
    assert topics == set(decoded), f"nothing arrived on {topics - set(decoded)}"
    def carried() -> dict[int, DetectionsMsg] | None:  # our own subscriber may hear a message a moment later
        with voyage.lock:
            by_wall = {m.stamp.wall_ns: m for m, _ in voyage.seen.values()}
        return by_wall if all(t in by_wall for t, _ in decoded["/camera/annotations"]) else None

    by_wall = wait_until(carried, 10, "the annotated detections on our own zenoh subscriber")
    for log_time, annotations in decoded["/camera/annotations"]:
        message = by_wall[log_time]  # the boxes of a message zenoh carried, one outline each
        assert len(annotations.points) == len(message.detections)
    fix = decoded["/vessel/fix"][-1][1]
    assert (fix.latitude, fix.longitude) == (52.0, 4.0)
    image = decoded["/camera/image"][-1][1]
    assert image.format == "jpeg" and cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_COLOR) is not None
    assert decoded["/status"][-1][1]["vessel"] == voyage.config.vessel.name
    grid = decoded["/drivable_grid"][-1][1]
    assert grid.column_count == 200 and len(grid.data) == 200 * 200 * grid.cell_stride


def usv_edge(*args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([str(Path(sys.executable).parent / "usv-edge"), *args], text=True, **kwargs)


def test_usv_edge_foxglove_serves_a_runtime_from_another_process(voyage: Voyage) -> None:
    web = free_port()
    connect = voyage.config.zenoh.listen[0]
    shore = usv_edge("foxglove", "--connect", connect, "--prefix", voyage.config.zenoh.prefix, "--port", "0",
                     "--web-port", str(web), "--duration", "60", stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    try:
        assert "crew page: http://127.0.0.1:" in shore.stdout.readline()

        def detections() -> dict | None:
            try:
                return get_json(f"http://127.0.0.1:{web}/state.json")["detections"]
            except OSError:
                return None

        shown = wait_until(detections, 60, "detections on the shore's crew page", step_s=0.5)
        with voyage.lock:
            assert shown["seq"] in voyage.seen
    finally:
        shore.terminate()
        shore.wait(20)


def test_usv_edge_record_keeps_a_running_runtime(voyage: Voyage, tmp_path: Path) -> None:
    result = usv_edge("record", "--duration", "6", "--out", str(tmp_path), "--connect", voyage.config.zenoh.listen[0],
                      "--instance", voyage.instance, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out, err = result.communicate(timeout=120)
    assert result.returncode == 0, err[-2000:]
    assert re.match(r"recorded \d+ output messages, [1-9]\d* camera frames, [1-9]\d* radar frames", out), out
    topics = {m.topic for m in Recording.at(tmp_path).messages(decode=False)}
    assert {"/usv/detections", "/camera/image", "/radar/points"} <= topics


@pytest.fixture(scope="module")
def recording(voyage: Voyage) -> Path:
    """The voyage's recording, once the runtime has stopped (the files closed)."""
    time.sleep(2.0)  # a few more seconds on file
    voyage.stop()
    return voyage.out


def test_the_recording_decodes_channel_by_channel_and_holds_what_zenoh_carried(voyage: Voyage,
                                                                              recording: Path) -> None:
    read = Recording.at(recording)
    topics: dict[str, list] = {}
    for message in read.messages():
        topics.setdefault(message.topic, []).append(message)
    assert not read.truncated
    assert set(topics) >= {"/usv/detections", "/usv/drivable_grid", "/usv/camera_calib", "/camera/image",
                           "/camera/annotations", "/radar/points", "/obstacles", "/drivable_grid", "/tf",
                           "/vessel/fix", "/status", "/log"}
    with voyage.lock:
        seen = {seq: message for seq, (message, _) in voyage.seen.items()}
    recorded = [m.decoded for m in topics["/usv/detections"]]
    assert len(recorded) >= 5
    after = [m for m in recorded if m.seq >= min(seen)]  # the recorder may hear the first few before we do
    assert len(after) >= 5 and all(m == seen.get(m.seq) for m in after)  # exactly what zenoh carried
    assert all(m.log_time_ns == m.decoded.stamp.wall_ns for m in topics["/usv/detections"])  # at capture time
    image = topics["/camera/image"][-1].decoded
    frame = cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_COLOR)
    assert frame.shape == (voyage.config.camera.height, voyage.config.camera.width, 3)  # raw frames, full size
    points = radar_points(topics["/radar/points"][-1].decoded)
    assert len(points) > 0 and np.isfinite(points["range"]).all()
    assert topics["/usv/drivable_grid"][-1].decoded.cells.shape == (200, 200)


def test_replay_runs_the_recording_through_the_pipeline_and_agrees_with_it(recording: Path, tmp_path: Path) -> None:
    same = tmp_path / "same.toml"
    same.write_text("[perception]\nconf_threshold = 0.1\n")  # as the voyage ran
    result = subprocess.run([str(Path(sys.executable).parent / "usv-edge"), "replay", str(recording), "--json",
                             "--config", str(same)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(result.stdout)
    print(json.dumps(report))
    # compared = frames both runs processed: perception takes the newest frame in each run, and the
    # recorder keeps 5 of 30 frames a second, so on a busy machine the two runs share only a few
    assert report["frames"]["compared"] >= 1, report
    detections = report["detections"]
    if detections["matched"] + detections["only_recorded"] + detections["only_replayed"]:
        assert detections["agreement"] >= 0.5, report  # the same model on the same frames (JPEG aside)
    assert report["grid"]["cells_compared"] > 0 and report["grid"]["changed_fraction"] < 0.2, report
    assert report["latency_ms"]["recorded_p50"] and report["latency_ms"]["replayed_p50"]

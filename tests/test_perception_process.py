"""The perception process for real: spawned by the supervisor, fed through real shared-memory rings
by this test acting as the sensor drivers, running a real exported model. Its degraded modes
(radar lost, camera lost) and its refusal of a model that contradicts the configuration."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from helpers import free_port, new_instance, runtime_config, specs, wait_until

from edge_runtime.config import RuntimeConfig, config_from_toml
from edge_runtime.interfaces.records import (
    CameraFrame, RadarFrame, camera_record_bytes, encode_camera, encode_radar, radar_record_bytes,
)
from edge_runtime.interfaces.messages import OCCUPIED, decode_perception
from edge_runtime.model_metadata import ModelMetadata
from edge_runtime.perception import process as perception_process
from edge_runtime.perception.process import ModelMismatch, check_model
from edge_runtime.runtime.health import read_health
from edge_runtime.runtime.shm import LatestRing, ring_name, unlink_instance
from edge_runtime.runtime.stamps import Stamp
from edge_runtime.runtime.supervisor import Supervisor
from edge_runtime.synth.world import SynthConfig, SyntheticWorld

# --------------------------------------------------------------------------- model checks


def test_a_model_contradicting_the_config_is_refused(model_path: Path) -> None:
    metadata = ModelMetadata.from_file(model_path)
    config = runtime_config(model_path, free_port())
    check_model(metadata, config.perception, config.origin, "m.onnx")  # nothing pinned: accepted
    for toml, field in (('classes = ["boat", "buoy"]', "perception.classes"), ("radar_frames = 5", "perception.radar_frames"),
                        ("input_width = 320", "perception.input_width")):
        config = config_from_toml(f"[perception]\nmodel = \"{model_path}\"\n{toml}", "vessel.toml")
        with pytest.raises(ModelMismatch, match=rf"vessel.toml: {field} is .* but the model m.onnx has"):
            check_model(metadata, config.perception, config.origin, "m.onnx")
    # the process refuses to start and says why in its health record
    instance = new_instance()
    config = config_from_toml(f"[perception]\nmodel = \"{model_path}\"\ninput_height = 320", "vessel.toml")
    try:
        with pytest.raises(ModelMismatch, match="input_height is 320 but the model"):
            perception_process.main(config, instance, "perception")
        record = read_health(instance, ["perception"])["perception"]
        assert record.state == "failed" and "input_height is 320" in record.reason
    finally:
        unlink_instance(instance)


# --------------------------------------------------------------------------- degraded modes


class Drivers:
    """This test as the sensor drivers: synthetic frames into the real camera and radar rings."""

    def __init__(self, instance: str, config: RuntimeConfig) -> None:
        cam = config.camera
        self.camera = LatestRing(ring_name(instance, "camera"), camera_record_bytes(cam.width, cam.height), 4, create=True)
        self.radar = LatestRing(ring_name(instance, "radar"), radar_record_bytes(config.radar.max_points), 16,
                                create=True)
        self.world = SyntheticWorld(SynthConfig(width=cam.width, height=cam.height, seed=4))
        self.events = iter(self.world.sequence(600.0))
        self.seq = {"camera": 0, "radar": 0}
        self.written: dict[int, Stamp] = {}

    def step(self, camera: bool, radar: bool) -> None:
        """Deliver the next synthetic event (if that sensor is on), paced at real time."""
        event = next(self.events)
        kind = event.kind
        if (kind == "camera" and camera) or (kind == "radar" and radar):
            stamp = Stamp.now(self.seq[kind])
            if kind == "camera":
                self.camera.write(encode_camera(CameraFrame(stamp, event.image, "test", self.world.calib)), stamp)
                self.written[stamp.seq] = stamp
            else:
                self.radar.write(encode_radar(RadarFrame(stamp, event.radar, "test")), stamp)
            self.seq[kind] += 1
        time.sleep(1 / 45)  # 30 Hz camera + 15 Hz radar events


def _run_until(drivers: Drivers, output: list, camera: bool, radar: bool, accept, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        drivers.step(camera, radar)
        ring = output[0] or _attach(output)
        record = ring.latest() if ring else None
        if record is not None:
            frame = decode_perception(record.payload)
            if accept(frame):
                return frame
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


def _attach(output: list) -> LatestRing | None:
    try:
        output[0] = LatestRing(output[1])
    except FileNotFoundError:
        return None
    return output[0]


def test_radar_lost_and_camera_lost_keep_perception_going(model_path: Path) -> None:
    instance = new_instance()
    config = runtime_config(model_path, free_port())
    drivers = Drivers(instance, config)
    supervisor = Supervisor(config, instance, specs("perception"))
    output: list = [None, ring_name(instance, "perception")]
    try:
        supervisor.start()
        both = _run_until(drivers, output, True, True, lambda f: f.detections.radar_seqs and not f.detections.degraded,
                          120, "a frame with camera and radar")
        msg = both.detections
        assert msg.camera_seq in drivers.written
        assert msg.stamp.mono_ns == drivers.written[msg.camera_seq].mono_ns  # the camera's capture time
        assert both.grid.stamp == msg.stamp and both.grid.seq == msg.seq
        assert set(msg.latency_ms) >= {"sync", "preprocess", "inference", "postprocess", "fusion", "grid", "total"}

        lost_radar = _run_until(drivers, output, True, False, lambda f: f.detections.degraded == ["radar_lost"],
                                30, "radar_lost")
        assert lost_radar.detections.radar_seqs == [] and lost_radar.detections.camera_seq >= 0
        assert lost_radar.detections.seq > msg.seq

        lost_camera = _run_until(drivers, output, False, True, lambda f: f.detections.degraded == ["camera_lost"],
                                 30, "camera_lost")
        radar_only = lost_camera.detections
        assert radar_only.camera_seq == -1 and len(radar_only.radar_seqs) == 1 and radar_only.detections == []
        counts = lost_camera.grid.counts()
        assert counts["free"] == 0 and counts["occupied"] > 0  # radar returns above water marked, no water claimed
        assert (lost_camera.grid.cells == OCCUPIED).sum() < 0.05 * lost_camera.grid.cells.size
        record = wait_until(lambda: (r := read_health(instance, ["perception"])["perception"]) and
                            "camera_lost" in r.reason and r, 5, "perception health naming camera_lost")
        assert record.state == "degraded" and record.rates_hz.get("frames", 0) > 0

        recovered = _run_until(drivers, output, True, True, lambda f: not f.detections.degraded, 30, "recovery")
        assert recovered.detections.camera_seq >= 0 and recovered.detections.radar_seqs
    finally:
        supervisor.stop()
        for ring in (drivers.camera, drivers.radar, output[0]):
            if ring is not None:
                ring.close()
        unlink_instance(instance)

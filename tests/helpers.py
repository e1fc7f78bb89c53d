"""Test helpers shared across test files (import as ``from helpers import ...``): dataset roots,
the exported test model, free ports, instance names, runtime configurations, and a publisher
process the test feeds as perception would."""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import socket
import time
import uuid
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh

from edge_runtime.config import RuntimeConfig, config_from_toml
from edge_runtime.inference import OPENVINO, load_plugin
from edge_runtime.interfaces.records import CameraFrame, encode_camera
from edge_runtime.interfaces.messages import Detection, DetectionsMsg, TimeStamp, encode_detections, encode_perception
from edge_runtime.outputs.zenoh_session import zenoh_config
from edge_runtime.perception.grid import GridSpec
from edge_runtime.runtime import streams
from edge_runtime.runtime.health import HealthReporter
from edge_runtime.runtime.processes import PROCESSES
from edge_runtime.runtime.shm import LatestRing, unlink_instance
from edge_runtime.runtime.stamps import Stamp
from edge_runtime.runtime.supervisor import Supervisor
from edge_runtime.waterscenes.schema import SEMANTIC_CLASSES, Sample
from edge_runtime.waterscenes.writer import WaterScenesWriter


def write_root(root: Path, frames: Iterable[tuple[Sample, str]],
               semantic_classes: Sequence[str] = SEMANTIC_CLASSES) -> Path:
    """A WaterScenes root written by the real writer: each (sample, split) in order, the semantic
    masks in the ``semantic_classes`` order."""
    with WaterScenesWriter(root, semantic_classes=semantic_classes) as writer:
        for sample, split in frames:
            writer.write(sample, split)
    return root


ROOT = Path(__file__).resolve().parents[1]
MODEL_INPUT = (256, 256)  # the smallest size the model takes: the fastest test model
# what decides the exported graph: a change to any of these re-exports the cached test model
MODEL_SOURCES = ("training/model", "training/export", "training/decode.py", "training/data/normalize.py",
                 "training/engine/config.py", "training/engine/checkpoint.py", "edge_runtime/inference.py",
                 "edge_runtime/model_metadata.py", "edge_runtime/preprocess/revp.py")


@functools.cache
def untrained_model(cache_dir: Path) -> Path:
    """A random-weights ASY-VRNet nano exported by `usv-train export`'s code, cached by the hash of
    the code that makes it (exporting takes a minute and a half on two cores)."""
    digest = hashlib.sha256()
    for name in MODEL_SOURCES:
        for path in sorted((ROOT / name).rglob("*.py")) if (ROOT / name).is_dir() else [ROOT / name]:
            digest.update(path.read_bytes())
    path = cache_dir / f"asy-vrnet-nano-untrained-{digest.hexdigest()[:16]}.onnx"
    if not path.exists():
        from training.export.export import export_untrained

        for stale in cache_dir.glob("asy-vrnet-nano-untrained-*.onnx"):  # made by older code
            stale.unlink()
        export_untrained("asy-vrnet-nano", path, input_size=MODEL_INPUT, seed=0, verify_frames=1)
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def new_instance() -> str:
    return f"t{os.getpid()}_{uuid.uuid4().hex[:8]}"


def runtime_config(model: Path, port: int, **sections: dict) -> RuntimeConfig:
    """A loopback configuration: zenoh peer on ``port``, multicast off, no MAVLink, the test model;
    ``sections`` (e.g. ``outputs={"preview_hz": 4.0}``) override or add keys."""
    tables = {
        "vessel": {"name": "test-vessel"},
        "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False},
        "perception": {"model": str(model), "threads": 2},
        "outputs": {"preview_hz": 2.0, "status_hz": 2.0},
        "mavlink": {"enabled": False},
        "supervisor": {"startup_timeout_s": 120.0},
    }
    for name, values in sections.items():
        tables.setdefault(name.replace("__", "."), {}).update(values)
    text = "\n".join(f"[{name}]\n" + "\n".join(f"{k} = {json.dumps(v)}" for k, v in values.items())
                     for name, values in tables.items())
    return config_from_toml(text, "test.toml")


def specs(*names: str) -> list:
    return [spec for spec in PROCESSES if spec.name in names]


def wait_until(condition, timeout_s: float, what: str, step_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        result = condition()
        if result:
            return result
        time.sleep(step_s)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


@dataclass
class RunningPublisher:
    """A publisher process and the perception side played by the test."""

    instance: str
    port: int
    config: RuntimeConfig
    perception: LatestRing
    camera: LatestRing
    health: HealthReporter
    seq: int = 0
    written: dict[int, bytes] = field(default_factory=dict)

    @property
    def prefix(self) -> str:
        return self.config.zenoh.prefix

    def write(self, degraded: list[str] | None = None) -> DetectionsMsg:
        """One camera frame and the perception record made of it."""
        stamp = Stamp.now(self.seq)
        image = np.full((self.config.camera.height, self.config.camera.width, 3), (90, 80, 60), np.uint8)
        self.camera.write(encode_camera(CameraFrame(stamp, image, "test")), stamp)
        detections = DetectionsMsg(
            self.seq, TimeStamp(stamp.mono_ns, stamp.wall_ns), self.seq, [self.seq], {"total": 12.5}, degraded or [],
            [Detection(4, "boat", 0.9, (100.0, 150.0, 220.0, 210.0), 31.5, -6.0, -1.0, 0.5, (31.33, -3.29), "radar", 7)],
        )
        cells = np.zeros((GridSpec().rows, GridSpec().cols), np.uint8)
        cells[:, self.seq % 200] = 2
        grid = GridSpec().message(self.seq, detections.stamp, cells)
        self.perception.write(encode_perception(detections, grid), stamp)
        self.written[self.seq] = encode_detections(detections)
        self.health.tick("frames")
        self.health.set_state("degraded" if degraded else "ok", ", ".join(degraded or []))
        self.health.beat()
        self.seq += 1
        return detections

    def write_garbage(self) -> None:
        self.perception.write(b"\x05\x00\x00\x00junk!", Stamp.now(self.seq))
        self.seq += 1


@contextlib.contextmanager
def running_publisher(model: Path) -> Iterator[tuple[RunningPublisher, Supervisor]]:
    instance, port = new_instance(), free_port()
    config = runtime_config(model, port, outputs={"preview_width": 320, "preview_hz": 4.0, "status_hz": 4.0})
    perception = streams.open_writer(streams.PERCEPTION, instance, config)
    camera = streams.open_writer(streams.CAMERA, instance, config)
    health = HealthReporter(instance, "perception")
    supervisor = Supervisor(config, instance, specs("publisher"))
    try:
        supervisor.start()
        yield RunningPublisher(instance, port, config, perception, camera, health), supervisor
    finally:
        supervisor.stop()
        for ring in (perception, camera):
            ring.close()
        health.close()
        unlink_instance(instance)


def subscriber_session(port: int) -> zenoh.Session:
    """A peer that keeps trying to reach the publisher (which may still be starting)."""
    return zenoh.open(zenoh_config("peer", connect=[f"tcp/127.0.0.1:{port}"]))


def openvino_device_types() -> set[str]:
    """The device types the OpenVINO plugin offers on this machine, loaded as the runtime loads it;
    skips the test where the plugin is not installed. Empty on AMD CPUs: the plugin discovers Intel
    hardware only (edge_runtime.inference.plugin_hint)."""
    pytest.importorskip("onnxruntime_ep_openvino", reason="no OpenVINO plugin (x86_64 only): pip install -e '.[openvino]'")
    import onnxruntime as ort

    load_plugin(OPENVINO)
    return {d.device.type.name for d in ort.get_ep_devices() if d.ep_name == OPENVINO}


def require_openvino_cpu() -> None:
    """Skip unless OpenVINO can run on this machine's CPU."""
    if "CPU" not in openvino_device_types():
        pytest.skip("the OpenVINO plugin offers no CPU device here (it takes Intel CPUs only); "
                    "the fallback to onnxruntime's CPU provider is tested instead")

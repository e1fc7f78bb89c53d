"""End to end, as on the vessel: `usv-train synth` writes a small WaterScenes dataset, the
supervisor runs the replay driver, perception (a real exported model) and the publisher as OS
processes, and a zenoh peer on loopback checks what arrives: schemas, stamps, sequences, status.
With the bundled trained demo model, the detections must also match the replayed labels."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from helpers import free_port, new_instance, runtime_config, subscriber_session

from edge_runtime.config import BUNDLED_MODEL
from edge_runtime.interfaces.messages import DetectionsMsg, decode_detections, decode_grid, decode_status
from edge_runtime.postprocess.nms import iou_one_to_many
from edge_runtime.runtime.shm import unlink_instance
from edge_runtime.runtime.supervisor import Supervisor
from edge_runtime.waterscenes.reader import WaterScenes

FRAMES = 6
RATE_HZ = 4.0
MIN_HEIGHT_PX = 32  # label height in the 640x360 frame the model must resolve
MIN_RECALL, MIN_PRECISION = 0.35, 0.6  # measured 14/26 and 17/19 (docs/models.md); a misplaced box or class scores ~0


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("e2e") / "synth"
    subprocess.run([sys.executable, "-m", "training.cli", "synth", "--out", str(root), "--frames", str(FRAMES),
                    "--seed", "3", "--size", "640x360", "--split", "0,0,1"], check=True, capture_output=True, timeout=300)
    return root


def _replay(model: Path, dataset: Path, seconds: float, enough) -> tuple[list[DetectionsMsg], list, list]:
    """Run the whole runtime on the replay; collect detections, grids and statuses from zenoh."""
    instance, port = new_instance(), free_port()
    config = runtime_config(
        model, port,
        camera={"driver": "replay", "width": 640, "height": 360},
        camera__replay={"path": str(dataset), "rate_hz": RATE_HZ, "loop": True},
        radar={"driver": "replay"},
        perception={"radar_window_s": 0.5},
    )
    supervisor = Supervisor(config, instance)
    detections, grids, statuses = [], [], []
    prefix = config.zenoh.prefix
    try:
        supervisor.start()
        with subscriber_session(port) as session:
            samples = session.declare_subscriber(f"{prefix}/**")
            deadline = time.monotonic() + seconds
            while time.monotonic() < deadline and not enough(detections, statuses):
                supervisor.poll()
                sample = samples.try_recv()
                if sample is None:
                    time.sleep(0.02)
                    continue
                topic = str(sample.key_expr).rsplit("/", 1)[-1]
                payload = sample.payload.to_bytes()
                if topic == "detections":
                    detections.append((decode_detections(payload), time.time_ns()))
                elif topic == "drivable_grid":
                    grids.append(decode_grid(payload))
                elif topic == "status":
                    statuses.append(decode_status(payload))
    finally:
        supervisor.stop()
        unlink_instance(instance)
    return detections, grids, statuses


def _healthy(statuses: list) -> bool:
    return any(s.health == "ok" for s in statuses)


def test_replay_through_the_runtime_arrives_well_formed(model_path: Path, dataset: Path) -> None:
    received, grids, statuses = _replay(model_path, dataset, 150,
                                        lambda d, s: len(d) >= 6 and any(m.radar_seqs for m, _ in d) and _healthy(s))
    assert len(received) >= 6, f"only {len(received)} detections messages arrived"
    messages = [m for m, _ in received]
    seqs = [m.seq for m in messages]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # in order, none twice
    camera_seqs = [m.camera_seq for m in messages]
    assert camera_seqs == sorted(camera_seqs) and len(set(camera_seqs)) == len(camera_seqs)
    monos = [m.stamp.mono_ns for m in messages]
    assert monos == sorted(monos)
    for message, arrived_wall_ns in received:
        # stamped with the capture time: before arrival, and not long before
        assert 0 < (arrived_wall_ns - message.stamp.wall_ns) / 1e9 < 30
        assert 0 < message.latency_ms["total"] < 30_000
        assert message.degraded in ([], ["radar_lost"])
        for det in message.detections:
            assert det.range_source in ("radar", "water_plane", "none")
            x1, y1, x2, y2 = det.box_xyxy
            assert 0 <= x1 <= x2 <= 640 and 0 <= y1 <= y2 <= 360
    assert any(m.radar_seqs and not m.degraded for m in messages), "radar was never fused"
    by_seq = {g.seq: g for g in grids}
    paired = [m for m in messages if m.seq in by_seq]
    assert paired, "no grid arrived with any detections message"
    for message in paired:
        grid = by_seq[message.seq]
        assert grid.stamp == message.stamp and (grid.rows, grid.cols, grid.cell_m) == (200, 200, 0.5)
        assert grid.counts()["unknown"] > 0  # outside the field of view
    assert _healthy(statuses), [s.degraded for s in statuses]
    final = [s for s in statuses if s.health == "ok"][-1]
    assert {"sensors", "perception", "publisher"} <= set(final.components)
    assert all(final.components[n].state == "ok" for n in ("sensors", "perception", "publisher"))
    assert final.components["perception"].latency_ms["inference"]["p50"] > 0


def test_bundled_model_detects_the_replayed_objects(dataset: Path) -> None:
    """The trained demo model through the whole runtime finds the replayed frames' objects where it
    can resolve them: objects at least 32 px tall in the camera frame (16 px in the 320x192 input),
    matched with IoU >= 0.5 and the right class. Its val scores (docs/models.md) bound what to ask."""
    received, _, _ = _replay(BUNDLED_MODEL, dataset, 150, lambda d, s: len(d) >= 2 * FRAMES)
    scenes = WaterScenes(dataset)
    ids = scenes.ids()
    matched = labelled = predicted = correct = 0
    for message, _ in received:
        labels = scenes.load(ids[message.camera_seq % len(ids)], with_image=False).boxes  # replay plays frames in order, looping
        boxes = np.array([d.box_xyxy for d in message.detections], np.float64).reshape(-1, 4)
        classes = np.array([d.class_id for d in message.detections])
        truth = labels.xyxy.astype(np.float64)
        resolvable = truth[:, 3] - truth[:, 1] >= MIN_HEIGHT_PX
        labelled += int(resolvable.sum())
        for box, class_id in zip(truth[resolvable], labels.classes[resolvable]):
            same = classes == class_id
            matched += bool(same.any() and iou_one_to_many(box, boxes[same]).max() >= 0.5)
        for box, class_id in zip(boxes, classes):  # a detection is right if it matches any label of its class
            same = labels.classes == class_id
            correct += bool(same.any() and iou_one_to_many(box, truth[same]).max() >= 0.5)
        predicted += len(boxes)
    assert labelled > 0 and predicted > 0
    assert matched / labelled >= MIN_RECALL, f"recall {matched}/{labelled}"
    assert correct / predicted >= MIN_PRECISION, f"precision {correct}/{predicted}"

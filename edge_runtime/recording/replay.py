"""`usv-edge replay`: a recording through the pipeline again, and how the new outputs differ.

The runtime runs with ``[camera] driver = "mcap"`` on the recording (its own zenoh port, no
autopilot link, no dashboard or recorder), and a subscriber here collects its detections and
grids. Frames pair up by capture: the replay's camera frame k is the recording's k-th
``/camera/image`` message, whose capture time is the stamp of the recorded detections and grid
of that frame. For each pair: detections matched greedily by class and IoU, the grid cells whose
state changed, and the capture-to-output latency of both runs.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from edge_runtime import topics
from edge_runtime.drivers.mcap import CAMERA_TOPIC
from edge_runtime.interfaces.messages import DetectionsMsg, GridMsg, MessageError
from edge_runtime.postprocess.nms import iou_one_to_many
from edge_runtime.recording.reader import Recording
from edge_runtime.recording.recorder import RAW_TOPICS

SETTLE_S = 3.0  # after the recording ends, outputs still on their way
EXTRA_S = 90.0  # beyond the recording's own length: start-up, model loading


def match(recorded: DetectionsMsg, replayed: DetectionsMsg, threshold: float) -> tuple[list[float], int, int]:
    """Greedy one-to-one matching of same-class boxes, best IoU first: (IoUs of the pairs,
    recorded boxes left over, replayed boxes left over)."""
    boxes = np.array([b.box_xyxy for b in replayed.detections], np.float64).reshape(-1, 4)
    pairs = []
    for i, a in enumerate(recorded.detections):
        overlap = iou_one_to_many(np.asarray(a.box_xyxy, np.float64), boxes)
        pairs += [(float(overlap[j]), i, j) for j, b in enumerate(replayed.detections) if a.class_id == b.class_id]
    pairs.sort(reverse=True)
    used_a, used_b, ious = set(), set(), []
    for value, i, j in pairs:
        if value >= threshold and i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            ious.append(value)
    return ious, len(recorded.detections) - len(used_a), len(replayed.detections) - len(used_b)


def grid_changed(a: GridMsg, b: GridMsg) -> int | None:
    """Cells whose state differs; None when the grids do not cover the same cells."""
    if a.cells.shape != b.cells.shape or (a.x_min, a.y_min, a.cell_m) != (b.x_min, b.y_min, b.cell_m):
        return None
    return int(np.count_nonzero(a.cells != b.cells))


@dataclasses.dataclass
class Recorded:
    camera_ns: list[int]  # capture times of the recorded camera frames, in order
    detections: dict[int, DetectionsMsg]  # by capture wall time
    grids: dict[int, GridMsg]
    first_image: np.ndarray | None
    span_s: float


def load(path: Path) -> tuple[Recording, Recorded]:
    recording = Recording.at(path)
    camera, detections, grids, first = [], {}, {}, None
    for message in recording.messages({CAMERA_TOPIC, RAW_TOPICS["detections"], RAW_TOPICS["drivable_grid"]}):
        if message.topic == CAMERA_TOPIC:  # the frames the mcap driver plays, in its order
            camera.append(message.log_time_ns)
            if first is None:
                first = cv2.imdecode(np.frombuffer(message.decoded.data, np.uint8), cv2.IMREAD_COLOR)
        elif message.topic == RAW_TOPICS["detections"]:
            detections[message.decoded.stamp.wall_ns] = message.decoded
        else:
            grids[message.decoded.stamp.wall_ns] = message.decoded
    span = (camera[-1] - camera[0]) / 1e9 if len(camera) > 1 else 0.0
    return recording, Recorded(camera, detections, grids, first, span)


class Collected:
    """The replay's detections and grids, from zenoh's thread."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.detections: list[DetectionsMsg] = []
        self.grids: dict[int, GridMsg] = {}  # by capture mono time
        self.last = time.monotonic()

    def on_sample(self, sample: Any) -> None:
        """Detections and grids, told apart by their topic, decoded by its decoder."""
        topic = topics.topic_of(sample.key_expr)
        if topic is None or topic.suffix not in ("detections", "drivable_grid"):
            return
        try:
            message = topic.decode(bytes(sample.payload))
        except MessageError:
            return
        with self.lock:
            if isinstance(message, GridMsg):
                self.grids[message.stamp.mono_ns] = message
            else:
                self.detections.append(message)
                self.last = time.monotonic()


def replay(path: Path, config_path: Path | None, model: Path | None, rate_hz: float, speed: float,
           threshold: float) -> dict[str, Any]:
    import zenoh

    from edge_runtime.bench.pipeline import isolated
    from edge_runtime.outputs.zenoh_session import zenoh_config
    from edge_runtime.run import configured
    from edge_runtime.runtime.health import read_health
    from edge_runtime.runtime.preflight import preflight
    from edge_runtime.runtime.supervisor import Supervisor, default_instance

    recording, recorded = load(path)
    config = configured(config_path, model)
    camera = config.camera
    if recorded.first_image is not None:
        camera = dataclasses.replace(camera, width=recorded.first_image.shape[1], height=recorded.first_image.shape[0])
    camera = dataclasses.replace(camera, driver="mcap", calib="", mcap=dataclasses.replace(
        camera.mcap, path=str(Path(path).resolve()), rate_hz=rate_hz, speed=speed, loop=False))
    config = isolated(dataclasses.replace(
        config, camera=camera, radar=dataclasses.replace(config.radar, driver="mcap"),
        mavlink=dataclasses.replace(config.mavlink, enabled=False),
        dashboard=dataclasses.replace(config.dashboard, enabled=False),
        recorder=dataclasses.replace(config.recorder, enabled=False)))
    preflight(config, model_from_option=model is not None)
    instance = default_instance(config) + "_replay"
    supervisor = Supervisor(config, instance)
    collected = Collected()
    session = zenoh.open(zenoh_config("peer", (), config.zenoh.listen, False))
    subscriber = session.declare_subscriber(f"{config.zenoh.prefix}/**", collected.on_sample)
    started = time.monotonic()
    deadline = started + recorded.span_s / (speed if rate_hz == 0 else 1.0) + EXTRA_S
    if rate_hz > 0:
        deadline += len(recorded.camera_ns) / rate_hz
    try:
        supervisor.start()
        while time.monotonic() < deadline:
            supervisor.poll()
            sensors = read_health(instance, ["sensors"])["sensors"]
            finished = sensors is not None and "end of the recording" in sensors.reason
            if finished and time.monotonic() - collected.last > SETTLE_S:
                break
            time.sleep(0.2)
    finally:
        subscriber.undeclare()
        session.close()
        supervisor.stop()
    return compare(recorded, collected, threshold, recording.truncated, time.monotonic() - started,
                   str(config.model_path()))


def compare(recorded: Recorded, collected: Collected, threshold: float, truncated: list[str], wall_s: float,
            model: str) -> dict[str, Any]:
    ious: list[float] = []
    only_recorded = only_replayed = compared = changed_cells = grid_cells = 0
    latency_recorded, latency_replayed = [], []
    for message in collected.detections:
        if not 0 <= message.camera_seq < len(recorded.camera_ns):
            continue
        capture = recorded.camera_ns[message.camera_seq]
        old = recorded.detections.get(capture)
        if old is None:
            continue  # perception skipped that frame in the recorded run
        compared += 1
        pair_ious, left_a, left_b = match(old, message, threshold)
        ious += pair_ious
        only_recorded += left_a
        only_replayed += left_b
        latency_recorded.append(old.latency_ms.get("total", np.nan))
        latency_replayed.append(message.latency_ms.get("total", np.nan))
        old_grid, new_grid = recorded.grids.get(capture), collected.grids.get(message.stamp.mono_ns)
        if old_grid is not None and new_grid is not None:
            changed = grid_changed(old_grid, new_grid)
            if changed is not None:
                changed_cells += changed
                grid_cells += old_grid.cells.size
    matched = len(ious)

    def p50(values: list[float]) -> float | None:
        finite = [v for v in values if np.isfinite(v)]
        return round(float(np.median(finite)), 1) if finite else None

    return {
        "model": model,
        "frames": {"recorded_camera": len(recorded.camera_ns), "recorded_outputs": len(recorded.detections),
                   "replayed_outputs": len(collected.detections), "compared": compared},
        "detections": {"matched": matched, "only_recorded": only_recorded, "only_replayed": only_replayed,
                       "iou_threshold": threshold, "mean_iou": round(float(np.mean(ious)), 3) if ious else None,
                       "agreement": round(2 * matched / (2 * matched + only_recorded + only_replayed), 3)
                       if matched + only_recorded + only_replayed else None},
        "grid": {"cells_compared": grid_cells, "cells_changed": changed_cells,
                 "changed_fraction": round(changed_cells / grid_cells, 4) if grid_cells else None},
        "latency_ms": {"recorded_p50": p50(latency_recorded), "replayed_p50": p50(latency_replayed)},
        "truncated_files": truncated,
        "wall_s": round(wall_s, 1),
    }


def print_report(report: dict[str, Any]) -> None:
    frames, det, grid, latency = report["frames"], report["detections"], report["grid"], report["latency_ms"]
    print(f"replayed through {report['model']} in {report['wall_s']} s: {frames['compared']} frames compared "
          f"({frames['recorded_camera']} camera frames recorded, {frames['recorded_outputs']} recorded outputs, "
          f"{frames['replayed_outputs']} replayed outputs)")
    print(f"detections: {det['matched']} matched (IoU >= {det['iou_threshold']}, mean {det['mean_iou']}), "
          f"{det['only_recorded']} only in the recording, {det['only_replayed']} only in the replay "
          f"(agreement {det['agreement']})")
    print(f"drivable grid: {grid['cells_changed']} of {grid['cells_compared']} cells changed "
          f"({grid['changed_fraction']})")
    print(f"latency p50: recorded {latency['recorded_p50']} ms, replayed {latency['replayed_p50']} ms")
    for line in report["truncated_files"]:
        print(f"note: {line}")

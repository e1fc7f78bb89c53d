"""The perception process: camera and radar rings in, one ``PerceptionFrame`` per camera frame out
(the ``perception`` ring, read by the publisher and the MAVLink bridge).

Per camera frame (``Pipeline.camera_frame``): pair it with its radar window (sync.py), letterbox
the image and draw the REVP map with the model's own constants, run the model, keep the
detections above ``[perception] conf_threshold`` after NMS, place each with radar or the water
plane (fusion.py), and build the drivable grid (grid.py).

Degraded modes, each named in the message's ``degraded`` list and in this process's health:
- ``radar_lost``: no radar frame in the window; inference continues camera-only on an empty REVP
  map (the model was trained to see "no return" as zeros) and ranges come from the water plane;
- ``camera_lost``: no camera frame for ``CAMERA_LOST_S``; every new radar frame still gives a
  message whose grid has the radar's returns above the water marked, the rest unknown.
A frame that cannot be processed (bad record, model error) is counted, logged and skipped.
Perception takes the newest camera frame, or the next one when that is due soon (freshness.py);
the frames it passes over are counted as ``skipped_camera``: skipped by design, not lost.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from edge_runtime.config import PerceptionConfig, RuntimeConfig
from edge_runtime.interfaces.records import CameraFrame, RadarFrame, RecordError, decode_camera, decode_radar
from edge_runtime.inference import OnnxModel
from edge_runtime.interfaces.messages import DetectionsMsg, GridMsg, TimeStamp, encode_perception
from edge_runtime.model_metadata import ModelMetadata
from edge_runtime.perception.fusion import FusionConfig, RadarScene, fuse
from edge_runtime.perception.freshness import CameraCadence
from edge_runtime.perception.geometry import CameraGeometry
from edge_runtime.perception.grid import GridLookup, GridSpec, mark_detections, mark_radar, unknown_cells
from edge_runtime.perception.sync import radar_window
from edge_runtime.postprocess import postprocess
from edge_runtime.precision import choose_precision
from edge_runtime.preprocess.letterbox import LetterboxTransform, letterbox_transform
from edge_runtime.preprocess.revp import revp_map
from edge_runtime.runtime import streams
from edge_runtime.runtime.health import HealthReporter
from edge_runtime.runtime.lifecycle import stop_requested
from edge_runtime.runtime.shm import DropCounter, LatestRing
from edge_runtime.runtime.stamps import Stamp
from edge_runtime.waterscenes.formats import read_calib
from edge_runtime.waterscenes.schema import Calibration

log = logging.getLogger(__name__)

CAMERA_LOST_S = 1.0  # no camera frame for this long: radar-only grid, "camera_lost"
POLL_S = 0.05  # how long one wait for a camera frame lasts before the loop looks at the radar
RADAR_LOST, CAMERA_LOST = "radar_lost", "camera_lost"


class ModelMismatch(ValueError):
    """The model's metadata contradicts the configuration."""


def check_model(metadata: ModelMetadata, perception: PerceptionConfig, origin: str, model: str) -> None:
    """Refuse a model whose classes, radar frames or input size differ from what the config pins."""
    pinned = {
        "perception.classes": (tuple(perception.classes), metadata.detection_classes, bool(perception.classes)),
        "perception.radar_frames": (perception.radar_frames, metadata.radar_frames, perception.radar_frames > 0),
        "perception.input_width": (perception.input_width, metadata.input_size[0], perception.input_width > 0),
        "perception.input_height": (perception.input_height, metadata.input_size[1], perception.input_height > 0),
    }
    for field, (wanted, found, is_pinned) in pinned.items():
        if is_pinned and wanted != found:
            raise ModelMismatch(
                f"{origin}: {field} is {_shown(wanted)} but the model {model} has {_shown(found)}: use a model "
                f"exported for {_shown(wanted)}, or change {field} (empty or 0 takes the model's own)"
            )


def _shown(value: object) -> str:
    return str(list(value)) if isinstance(value, tuple) else str(value)


@dataclass
class Placement:
    """Camera geometry, letterbox and grid lookup for one calibration and image size."""

    key: tuple
    geometry: CameraGeometry
    transform: LetterboxTransform
    lookup: GridLookup


class Pipeline:
    """One frame's work, free of process plumbing (tests and benchmarks drive it directly)."""

    def __init__(self, model: OnnxModel, config: RuntimeConfig) -> None:
        self.model, self.config = model, config
        self.metadata = model.metadata
        self.grid_spec = GridSpec(config.grid.cell_m, config.grid.ahead_m, config.grid.side_m)
        self.fusion = FusionConfig()
        self.fixed_calib = read_calib(config.camera.calib) if config.camera.calib else None
        self.calib: Calibration | None = self.fixed_calib
        self.placement: Placement | None = None

    def place(self, image_size: tuple[int, int], calib: Calibration | None) -> Placement:
        """The placement for this frame, rebuilt only when the calibration or the size changes.
        The configured calib file wins, then the driver's (sim, replay), then the mounting alone
        (``[camera] hfov_deg``, ideal pinhole, the radar level at the camera: give a calib file
        when the radar sits elsewhere)."""
        if self.fixed_calib is None and calib is not None:
            self.calib = calib
        cam = self.config.camera
        key = (image_size, None if self.calib is None else (self.calib.P.tobytes(), self.calib.T_camera_radar.tobytes()))
        if self.placement is None or self.placement.key != key:
            if self.calib is not None:
                geometry = CameraGeometry.from_calibration(self.calib, image_size, cam.height_m, cam.pitch_deg)
            else:
                geometry = CameraGeometry.from_mounting(image_size, cam.hfov_deg, cam.height_m, cam.pitch_deg)
            transform = letterbox_transform(image_size, self.metadata.input_size)
            self.placement = Placement(key, geometry, transform, GridLookup(self.grid_spec, geometry, transform))
            log.info("perception: geometry for %dx%d images (%s)", *image_size,
                     "calibration" if self.calib is not None else "mounting only")
        return self.placement

    def camera_frame(self, frame: CameraFrame, radar: list[RadarFrame], seq: int) -> tuple[DetectionsMsg, GridMsg]:
        timer = _StageTimer()
        perception = self.config.perception
        window = radar_window(frame.stamp.mono_ns, radar, self.metadata.radar_frames, perception.radar_window_s)
        height, width = frame.image.shape[:2]
        placement = self.place((width, height), frame.calib)
        geometry, transform = placement.geometry, placement.transform
        timer.lap("sync")
        image = transform.image(frame.image, self.metadata.letterbox_pad_value)
        revp = revp_map(window.points, transform, self.metadata.revp, geometry.calibration)
        timer.lap("preprocess")
        raw = self.model.run(image, revp)
        timer.lap("inference")
        found = postprocess(raw.boxes, raw.obj, raw.cls, conf_threshold=perception.conf_threshold,
                            iou_threshold=perception.iou_threshold)
        boxes = np.clip(transform.boxes_from(found.xyxy), 0, [width, height, width, height])
        timer.lap("postprocess")
        scene = None if window.lost else RadarScene.build(window.points, geometry, self.fusion)
        detections = fuse(boxes, found.scores, found.classes, self.metadata.detection_classes, scene, geometry,
                          self.fusion)
        timer.lap("fusion")
        cells = placement.lookup.camera_cells(raw.seg_map, self.metadata.drivable_index)
        mark_detections(cells, self.grid_spec, geometry, detections)
        if scene is not None:
            mark_radar(cells, self.grid_spec, scene)
        timer.lap("grid")
        stamp = TimeStamp(frame.stamp.mono_ns, frame.stamp.wall_ns)
        message = DetectionsMsg(seq, stamp, frame.stamp.seq, window.seqs, timer.finish(frame.stamp.mono_ns),
                                [RADAR_LOST] if window.lost else [], detections)
        return message, self.grid_spec.message(seq, stamp, cells)

    def radar_only(self, radar: RadarFrame, seq: int) -> tuple[DetectionsMsg, GridMsg]:
        """With the camera lost: the newest radar frame's returns above the water, nothing else."""
        timer = _StageTimer()
        cam = self.config.camera
        placement = self.placement or self.place((cam.width, cam.height), None)
        window = radar_window(radar.stamp.mono_ns, [radar], 1, self.config.perception.radar_window_s)
        cells = unknown_cells(self.grid_spec)
        mark_radar(cells, self.grid_spec, RadarScene.build(window.points, placement.geometry, self.fusion))
        timer.lap("grid")
        stamp = TimeStamp(radar.stamp.mono_ns, radar.stamp.wall_ns)
        message = DetectionsMsg(seq, stamp, -1, window.seqs, timer.finish(radar.stamp.mono_ns), [CAMERA_LOST], [])
        return message, self.grid_spec.message(seq, stamp, cells)


class _StageTimer:
    def __init__(self) -> None:
        self.stages: dict[str, float] = {}
        self._last = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.stages[stage] = round((now - self._last) * 1e3, 3)
        self._last = now

    def finish(self, capture_mono_ns: int) -> dict[str, float]:
        """The stages and ``total``: capture to now, so it includes the wait in the rings."""
        return {**self.stages, "total": round((time.monotonic_ns() - capture_mono_ns) / 1e6, 3)}


def _decoded(records: list, decode: Callable, health: HealthReporter, what: str) -> list:
    frames = []
    for record in records:
        try:
            frames.append(decode(record.payload))
        except RecordError as error:
            health.count(f"bad_{what}_records")
            log.warning("perception: skipped a %s record (seq %d): %s", what, record.stamp.seq, error)
    return frames


def main(config: RuntimeConfig, instance: str, name: str) -> None:
    """Process entry (runtime/processes.py): runs until ``stop_requested()``."""
    health = HealthReporter(instance, name)
    try:
        choice = choose_precision(config.perception.precision, config.model_path())
        model_path = choice.path
        health.extra["model"] = choice.describe()
        log.info("perception: %s model %s (precision %s on a %s CPU: %s)", choice.precision.upper(),
                 model_path.name, choice.requested, choice.cpu, choice.reason)
        model = OnnxModel(model_path, providers=config.perception.providers,
                          intra_op_threads=config.perception.threads)
        check_model(model.metadata, config.perception, config.origin, str(model_path))
    except Exception as error:
        health.set_state("failed", f"model: {error}")
        health.close()
        raise
    log.info("perception: %s %s on %s, input %dx%d, %d radar frame(s)", model.metadata.model_name,
             model.metadata.model_version, ",".join(model.providers), *model.metadata.input_size,
             model.metadata.radar_frames)
    pipeline = Pipeline(model, config)
    output = streams.open_writer(streams.PERCEPTION, instance, config)
    try:
        _loop(pipeline, output, health, instance)
    finally:
        output.close()
        health.close()


def _loop(pipeline: Pipeline, output: LatestRing, health: HealthReporter, instance: str) -> None:
    camera, radar = streams.reader(streams.CAMERA, instance), streams.reader(streams.RADAR, instance)
    camera_skips = DropCounter()
    cadence = CameraCadence()
    seq = output.last_seq + 1
    last_camera_seq, last_radar_seq = -1, -1
    last_camera_ns = time.monotonic_ns()
    radar_count = pipeline.metadata.radar_frames + 4  # a few more than used: the window picks by time
    while not stop_requested():
        health.beat()
        camera_ring, radar_ring = camera.ring(), radar.ring()
        if camera_ring is None:
            time.sleep(POLL_S)
        record = camera_ring.wait(last_camera_seq, POLL_S) if camera_ring is not None else None
        result = None
        try:
            if record is not None:
                record = cadence.freshest(camera_ring, record)
                cadence.observe(record.stamp)
                last_camera_seq, last_camera_ns = record.stamp.seq, time.monotonic_ns()
                health.count("skipped_camera", camera_skips.observe(record.stamp.seq))  # by design: the newest
                frames = _decoded([record], decode_camera, health, "camera")
                radar_records = radar_ring.recent(radar_count) if radar_ring is not None else []
                if frames:
                    result = pipeline.camera_frame(frames[0], _decoded(radar_records, decode_radar, health, "radar"),
                                                   seq)
            elif time.monotonic_ns() - last_camera_ns > CAMERA_LOST_S * 1e9:
                newest = radar_ring.latest() if radar_ring is not None else None
                if newest is None or time.monotonic_ns() - newest.stamp.mono_ns > CAMERA_LOST_S * 1e9:
                    health.set_state("failed", f"no camera frame for {CAMERA_LOST_S:g} s and no radar frame: "
                                               "nothing to perceive (see the camera and radar drivers' health)")
                elif newest.stamp.seq > last_radar_seq:
                    last_radar_seq = newest.stamp.seq
                    frames = _decoded([newest], decode_radar, health, "radar")
                    if frames:
                        result = pipeline.radar_only(frames[0], seq)
        except Exception as error:  # one bad frame must not stop perception: count, say why, go on
            health.count("failed_frames")
            health.set_state("degraded", f"frame processing failed: {type(error).__name__}: {error}")
            log.exception("perception: frame failed")
            continue
        if result is not None:
            _publish(output, health, *result, seq)
            seq += 1


def _publish(output: LatestRing, health: HealthReporter, message: DetectionsMsg, grid: GridMsg, seq: int) -> None:
    output.write(encode_perception(message, grid), Stamp(seq, message.stamp.mono_ns, message.stamp.wall_ns))
    health.tick("frames")
    for stage, ms in message.latency_ms.items():
        health.latency(stage, ms)
    health.count("detections", len(message.detections))
    if message.degraded:
        health.set_state("degraded", ", ".join(message.degraded))
    else:
        health.set_state("ok")

"""The voyage recorder: what the runtime publishes and what its sensors saw, into rotating MCAP files.

Outputs come from zenoh, as any dashboard reads them (``/usv/detections`` and
``/usv/drivable_grid`` exactly as published, and the Foxglove view of them, the same channels as
the live view: annotations, obstacles, grid, fixes, status, log). Raw inputs come from the
runtime's camera and radar rings on this computer, read like every other reader reads them
(latest wins, a writer never waits): camera frames as JPEG at ``[recorder] camera_hz`` and
``jpeg_quality`` on ``/camera/image``, every radar frame with every column on ``/radar/points``,
the calibration on ``/usv/camera_calib``; every message is logged at its capture time. Files:
``recording/files.py``. It runs as the optional ``recorder`` process, or as ``usv-edge record``
beside a running runtime.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import foxglove

from edge_runtime.config import RecorderConfig, RuntimeConfig
from edge_runtime.dashboards.feed import RuntimeFeed, Sample, local_endpoints
from edge_runtime.dashboards.foxglove_view import FoxgloveView, Mounting
from edge_runtime.interfaces.messages import DetectionsMsg, GridMsg, StatusMsg
from edge_runtime.interfaces.records import RecordError, decode_camera, decode_radar
from edge_runtime.recording.files import RotatingMcap
from edge_runtime.runtime import streams
from edge_runtime.runtime.shm import DropCounter
from edge_runtime.waterscenes.schema import Calibration

POLL_S = 0.02
RAW_TOPICS = {"detections": "/usv/detections", "drivable_grid": "/usv/drivable_grid", "calib": "/usv/camera_calib"}
GRID_SCHEMA = foxglove.Schema(
    name="usv-edge/grid/1", encoding="usv-edge",
    data=b"GridMsg of edge_runtime.interfaces.messages: decode with decode_grid (docs/interfaces.md)")

log = logging.getLogger(__name__)


def calibration_json(calib: Calibration) -> bytes:
    return json.dumps({"T_camera_radar": calib.T_camera_radar.tolist(), "P": calib.P.tolist()}).encode()


class Recorder:
    """One recording: a feed of zenoh outputs, the sensor rings of ``instance`` (None: outputs only)."""

    def __init__(self, feed: RuntimeFeed, section: RecorderConfig, name: str, instance: str | None,
                 mounting: Mounting | None) -> None:
        self.feed = feed
        self.section = section
        self.context = foxglove.Context()
        self.view = FoxgloveView(self.context, mounting, radar=section.radar)
        self.detections = foxglove.Channel(RAW_TOPICS["detections"], message_encoding="json", context=self.context)
        self.grid = foxglove.Channel(RAW_TOPICS["drivable_grid"], message_encoding="usv-edge/grid/1",
                                     schema=GRID_SCHEMA, context=self.context)
        self.calib = foxglove.Channel(RAW_TOPICS["calib"], message_encoding="json", context=self.context)
        self.files = RotatingMcap(Path(section.out), self.context, name, section.file_mb, section.file_s,
                                  section.budget_mb, section.min_free_mb, section.flush_s)
        self.camera = streams.reader(streams.CAMERA, instance, 1.0) if instance else None
        self.radar = streams.reader(streams.RADAR, instance, 1.0) if instance and section.radar else None
        self.counts: dict[str, int] = {"camera_frames": 0, "radar_frames": 0, "outputs": 0, "lost_while_off": 0,
                                       "bad_records": 0, "radar_frames_missed": 0}
        self._camera_seq = self._radar_seq = -1
        self._next_camera_ns = 0
        self._calib: bytes | None = None
        self._calib_file: Path | None = None
        self._radar_drops = DropCounter()

    def step(self) -> None:
        samples = self.feed.drain()
        if self.view.mounting is None and samples:
            info = self.feed.runtime_info()
            if info is not None:
                self.view.mounting = Mounting.from_camera_section(info.config["camera"])
        if not self.files.recording():
            self.counts["lost_while_off"] += len(samples)
            return
        for sample in samples:
            self._output(sample)
        self._camera()
        self._radar()
        self.files.check()

    def _output(self, sample: Sample) -> None:
        message = sample.message
        if isinstance(message, DetectionsMsg):
            self.detections.log(sample.payload, log_time=message.stamp.wall_ns)
            self.view.detections(message)
        elif isinstance(message, GridMsg):
            self.grid.log(sample.payload, log_time=message.stamp.wall_ns)
            self.view.drivable_grid(message)
        elif isinstance(message, StatusMsg):
            self.view.status_message(message, sample.payload)
        else:
            return  # the preview: the raw frames are recorded instead
        self.counts["outputs"] += 1

    def _camera(self) -> None:
        ring = self.camera.ring() if self.camera is not None and self.section.camera_hz > 0 else None
        if ring is None or time.monotonic_ns() < self._next_camera_ns:
            return  # copy a frame out only when one is due
        record = ring.latest(self._camera_seq)
        if record is None:
            return
        self._camera_seq = record.stamp.seq
        self._next_camera_ns = record.stamp.mono_ns + int(1e9 / self.section.camera_hz)
        try:
            frame = decode_camera(record.payload)
        except RecordError as error:
            self._bad(error)
            return
        if frame.calib is not None:
            calib = calibration_json(frame.calib)
            if calib != self._calib or self._calib_file != self.files.current:
                self.calib.log(calib, log_time=frame.stamp.wall_ns)
                self._calib, self._calib_file = calib, self.files.current
        ok, jpeg = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, self.section.jpeg_quality])
        if ok:
            self.view.camera_image(jpeg.tobytes(), frame.stamp.wall_ns, frame.image.shape[1])
            self.counts["camera_frames"] += 1

    def _radar(self) -> None:
        ring = self.radar.ring() if self.radar is not None else None
        newest = ring.latest(self._radar_seq) if ring is not None else None  # no copy unless there is a new one
        if newest is None:
            return
        missed = newest.stamp.seq - self._radar_seq - 1
        records = [newest] if missed <= 0 or self._radar_seq < 0 else ring.recent(missed + 1)
        for record in records:
            if record.stamp.seq <= self._radar_seq:
                continue
            self._radar_seq = record.stamp.seq
            self.counts["radar_frames_missed"] += self._radar_drops.observe(record.stamp.seq)
            try:
                frame = decode_radar(record.payload)
            except RecordError as error:
                self._bad(error)
                continue
            self.view.radar_points(frame.points, frame.stamp.wall_ns)
            self.counts["radar_frames"] += 1

    def _bad(self, error: Exception) -> None:
        self.counts["bad_records"] += 1
        if self.counts["bad_records"] in (1, 10, 100) or self.counts["bad_records"] % 1000 == 0:
            log.warning("recorder: %d bad ring records so far, the latest: %s", self.counts["bad_records"], error)

    def close(self) -> None:
        self.files.close()
        for reader in (self.camera, self.radar):
            if reader is not None:
                reader.close()


def record(connect: list[str], prefix: str, section: RecorderConfig, name: str, instance: str | None,
           mounting: Mounting | None, until: Callable[[], bool],
           on_step: Callable[[Recorder], None] | None = None) -> Recorder:
    """Record until ``until()``; the recorder, closed, with its counts."""
    with RuntimeFeed(connect, prefix) as feed:
        recorder = Recorder(feed, section, name, instance, mounting)
        try:
            while not until():
                recorder.step()
                if on_step is not None:
                    on_step(recorder)
                time.sleep(POLL_S)
        finally:
            recorder.close()
    return recorder


def main(config: RuntimeConfig, instance: str, name: str) -> None:
    """Process entry (runtime/processes.py, ``recorder``)."""
    from edge_runtime.dashboards.process import NICENESS
    from edge_runtime.runtime.health import HealthReporter
    from edge_runtime.runtime.lifecycle import stop_requested

    os.nice(NICENESS)
    health = HealthReporter(instance, name)
    camera = {key: getattr(config.camera, key) for key in ("width", "height", "hfov_deg", "height_m", "pitch_deg")}

    def stepped(recorder: Recorder) -> None:
        problem = recorder.files.problem
        health.set_state("degraded" if problem else "ok", problem)
        for counter, value in recorder.counts.items():
            health.counters[counter] = value
        health.counters["files_removed"] = recorder.files.files_removed
        health.beat()

    try:
        record(local_endpoints(config.zenoh), config.zenoh.prefix, config.recorder, config.vessel.name, instance,
               Mounting.from_camera_section(camera), stop_requested, stepped)
    except Exception as error:
        health.set_state("failed", f"{type(error).__name__}: {error}")
        raise
    finally:
        health.close()

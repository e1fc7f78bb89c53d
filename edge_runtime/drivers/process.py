"""The generic driver process: open the configured source, read, stamp, write the rings, and
reopen it with back-off when the device or stream is lost.

One process per source: ``sensors`` (sim and replay deliver camera and radar together),
``camera`` or ``radar``. Whatever the source, what leaves here is uniform: camera frames at the
configured size (resized, and the calibration scaled with them, when the device gives another
size), radar frames of at most ``[radar] max_points`` points, each with its capture stamp and a
per-stream sequence number that continues across restarts (so readers count drops, not resets).
A bad frame is counted and skipped; only ``SourceError`` (device lost) reopens the source, and
any other exception is a bug that crashes the process for the supervisor to restart and report.
"""

from __future__ import annotations

import logging
import time

import cv2
import numpy as np

from edge_runtime.config import RuntimeConfig
from edge_runtime.drivers import SourceError, build_source
from edge_runtime.interfaces.records import (
    MAX_RADAR_COLUMNS,
    CameraFrame,
    RadarFrame,
    encode_camera,
    encode_radar,
)
from edge_runtime.runtime import streams
from edge_runtime.runtime.backoff import Backoff
from edge_runtime.runtime.health import HealthReporter
from edge_runtime.runtime.lifecycle import stop_requested, wait_for_stop
from edge_runtime.runtime.logs import RateLimitedLog
from edge_runtime.runtime.stamps import Stamp
from edge_runtime.waterscenes import formats
from edge_runtime.waterscenes.schema import Calibration, RadarPoints

READ_TIMEOUT_S = 0.1
NO_DATA_S = 2.0  # open but silent this long: degraded (the source itself decides when it is lost)

log = logging.getLogger(__name__)
per_frame_log = RateLimitedLog(log)


class StreamWriter:
    """Stamps, normalises and writes the readings of one source into the camera and radar rings."""

    def __init__(self, config: RuntimeConfig, instance: str, name: str, health: HealthReporter) -> None:
        self.config = config
        self.health = health
        self.name = name
        camera_wanted = name in ("sensors", "camera")
        radar_wanted = name == "radar" or (name == "sensors" and config.radar.driver != "none")
        self.camera = streams.open_writer(streams.CAMERA, instance, config) if camera_wanted else None
        self.radar = streams.open_writer(streams.RADAR, instance, config) if radar_wanted else None
        self.seq = {kind: ring.last_seq + 1 for kind, ring in (("camera", self.camera), ("radar", self.radar)) if ring}
        self.fixed_calib = formats.read_calib(config.camera.calib) if config.camera.calib else None
        self.last_data = time.monotonic()

    def write(self, reading: tuple, source_name: str, calib: Calibration | None) -> None:
        kind, capture_mono_ns, data = reading[0], reading[1], reading[2]
        ring = self.camera if kind == "camera" else self.radar if kind == "radar" else None
        if ring is None:
            if kind not in ("camera", "radar"):
                self._bad(f"reading of unknown kind {kind!r}")
            return  # the other stream of a combined source, not configured: unused
        stamp = Stamp.at(self.seq[kind], capture_mono_ns) if capture_mono_ns else Stamp.now(self.seq[kind])
        try:
            if kind == "camera":
                payload = self._camera_payload(stamp, data, source_name, calib)
            else:
                payload = self._radar_payload(stamp, data, source_name)
            if payload is None:
                return
            ring.write(payload, stamp)
        except ValueError as error:  # cannot be encoded or does not fit its ring: this frame only
            self._bad(f"{kind}: {error}")
            return
        self.seq[kind] += 1
        self.last_data = time.monotonic()
        self.health.count(f"{kind}_frames")
        self.health.tick(kind)
        self.health.latency(f"{kind}_capture_to_ring", stamp.age_ms())

    def _bad(self, why: str) -> None:
        self.health.count("bad_frames")
        per_frame_log.warning("%s: bad frame skipped: %s", self.name, why)

    def _camera_payload(self, stamp: Stamp, image: object, source: str, calib: Calibration | None) -> bytes | None:
        if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3):
            self._bad(f"camera image is not H x W x 3 uint8: {getattr(image, 'shape', type(image).__name__)}")
            return None
        calib = self.fixed_calib or calib
        width, height = self.config.camera.width, self.config.camera.height
        if image.shape[:2] != (height, width):
            sx, sy = width / image.shape[1], height / image.shape[0]
            image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if sx < 1 else cv2.INTER_LINEAR)
            if calib is not None:  # pixels scale, so does the projection
                calib = Calibration(calib.T_camera_radar, np.diag([sx, sy, 1.0]) @ calib.P)
            self.health.count("resized_frames")
        return encode_camera(CameraFrame(stamp, image, source, calib))

    def _radar_payload(self, stamp: Stamp, points: object, source: str) -> bytes | None:
        if not isinstance(points, RadarPoints):
            self._bad(f"radar reading is {type(points).__name__}, not RadarPoints")
            return None
        limit = self.config.radar.max_points
        if len(points) > limit:
            self.health.count("radar_points_dropped", len(points) - limit)
            points = RadarPoints(points.data[:limit], points.columns)
        if len(points.columns) > MAX_RADAR_COLUMNS:
            self.health.count("radar_columns_dropped", len(points.columns) - MAX_RADAR_COLUMNS)
            points = RadarPoints(points.data[:, :MAX_RADAR_COLUMNS], points.columns[:MAX_RADAR_COLUMNS])
        return encode_radar(RadarFrame(stamp, points, source))

    def close(self) -> None:
        for ring in (self.camera, self.radar):
            if ring is not None:
                ring.close()


def main(config: RuntimeConfig, instance: str, name: str) -> None:
    """Process entry (the table's ``sensors``, ``camera`` and ``radar``)."""
    section = config.radar if name == "radar" else config.camera
    health = HealthReporter(instance, name)
    writer = StreamWriter(config, instance, name, health)
    timing = config.supervisor  # a source that delivered for the longest wait is stable: its next loss retries fast
    backoff = Backoff(timing.restart_backoff_s, timing.max_backoff_s, stable_s=timing.max_backoff_s)
    earlier: dict[str, int] = {}  # counters of the sources before this one: status totals survive a reopen
    try:
        while not stop_requested():
            source = build_source(section)
            try:
                source.open()
                log.info("%s: %s source open", name, section.driver)
                writer.last_data = time.monotonic()
                _pump(source, writer, health, section.driver, backoff, earlier)
            except SourceError as error:
                health.count("reconnects")
                delay = backoff.failed()
                health.set_state("degraded", f"{section.driver}: {error.reason}; reopening in {delay:.1f} s")
                _sleep_beating(health, delay)
            finally:
                source.close()
                for counter, value in source.counters.items():
                    earlier[counter] = earlier.get(counter, 0) + value
    finally:
        writer.close()
        health.close()


def _pump(source: object, writer: StreamWriter, health: HealthReporter, driver: str, backoff: Backoff,
          earlier: dict[str, int]) -> None:
    """Read until stopped (returns) or the source is lost (raises SourceError); the back-off's good
    period starts with the first reading."""
    label = f"{driver}:{getattr(source, 'name', driver)}"
    while not stop_requested():
        for reading in source.read(READ_TIMEOUT_S):
            backoff.succeeded()
            writer.write(reading, label, getattr(source, "calibration", None))
        for counter, value in source.counters.items():
            health.counters[counter] = earlier.get(counter, 0) + value
        silent_s = time.monotonic() - writer.last_data
        finished = getattr(source, "finished", False)
        if finished:
            health.set_state("degraded", f"{driver}: end of the recording (loop = false)")
        elif silent_s > NO_DATA_S:
            health.set_state("degraded", f"{driver}: no data for {silent_s:.0f} s")
        else:
            health.set_state("ok")
        health.beat()


def _sleep_beating(health: HealthReporter, seconds: float) -> None:
    end = time.monotonic() + seconds
    while not stop_requested() and time.monotonic() < end:
        wait_for_stop(min(0.2, end - time.monotonic()))
        health.beat()

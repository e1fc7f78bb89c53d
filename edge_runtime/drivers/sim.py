"""The ``sim`` driver: the synthetic world live, camera and radar from one source, paced in real
time by the world's own event timestamps.

The world is built from the ``[camera]`` section (size, field of view, height, pitch), so the
calibration it exposes (``calibration``) is the one perception must use, and the configured
mounting agrees with it by construction. Scenes run ``scene_s`` seconds each, then the next scene
starts. An event is rendered while the previous one waits for its due time. When rendering
cannot keep up (a busy machine), the world's clock is re-anchored to the moment the event is
ready (counted as ``late_resyncs``): the world runs slower, but no frame is ever stamped more
than ``LATE_TOLERANCE_NS`` before it existed, so a sensor's capture-to-publication latency never
includes the simulator's own lag (stamping those frames at their due time put up to one radar
period of rendering backlog into the pipeline benchmark's latency).
"""

from __future__ import annotations

import time
from collections.abc import Iterator

from edge_runtime.config import CameraConfig
from edge_runtime.drivers.base import SensorReading, wait_until_due
from edge_runtime.synth.world import SensorEvent, SynthConfig, SyntheticWorld
from edge_runtime.waterscenes.schema import Calibration

LATE_TOLERANCE_NS = 5_000_000  # later than this past its due time: re-anchor the clock, stamp it now


def world_for(section: CameraConfig) -> SyntheticWorld:
    """The synthetic world a ``[camera]`` section describes (also for tests and benchmarks)."""
    options = section.sim
    return SyntheticWorld(SynthConfig(
        width=section.width, height=section.height, seed=options.seed,
        conditions=tuple(options.conditions) or None, camera_hz=options.camera_hz, radar_hz=options.radar_hz,
        hfov_deg=section.hfov_deg, camera_height_m=section.height_m, camera_pitch_deg=section.pitch_deg,
        max_objects=options.max_objects,
    ))


class SimSource:
    """Source (contract 2) over ``SyntheticWorld.sequence``."""

    def __init__(self, section: CameraConfig) -> None:
        self.options = section.sim
        self.world = world_for(section)
        self.calibration: Calibration = self.world.calib
        self.counters: dict[str, int] = {"late_resyncs": 0, "scenes": 0}
        self.name = f"scene {self.options.scene}"
        self._scene = self.options.scene
        self._events: Iterator[SensorEvent] | None = None
        self._pending: SensorEvent | None = None
        self._first_timestamp = 0.0
        self._anchor_ns = 0

    @classmethod
    def from_config(cls, camera: CameraConfig) -> "SimSource":
        """The source of a ``[camera]`` section with driver = "sim" (it delivers the radar too)."""
        return cls(camera)

    def open(self) -> None:
        self._scene = self.options.scene
        self._start_scene()

    def _start_scene(self) -> None:
        self._events = self.world.sequence(self.options.scene_s, scene=self._scene, labels=False)
        self._pending = None
        self._first_timestamp = None
        self.name = f"scene {self._scene}"
        self.counters["scenes"] += 1

    def _next_event(self) -> SensorEvent:
        while True:
            try:
                event = next(self._events)
            except StopIteration:
                self._scene += 1
                self._start_scene()
                continue
            if self._first_timestamp is None:
                self._first_timestamp = event.timestamp
                self._anchor_ns = time.monotonic_ns()
            return event

    def read(self, timeout_s: float) -> list[SensorReading]:
        if self._events is None:
            raise RuntimeError("SimSource.read before open")  # a programming error, not a lost device
        if self._pending is None:
            self._pending = self._next_event()
        event = self._pending
        due_ns = self._anchor_ns + int((event.timestamp - self._first_timestamp) * 1e9)
        late_ns = wait_until_due(due_ns, timeout_s)
        if late_ns is None:
            return []
        if late_ns > LATE_TOLERANCE_NS:
            self._anchor_ns += late_ns
            due_ns += late_ns
            self.counters["late_resyncs"] += 1
        self._pending = None
        data = event.image if event.kind == "camera" else event.radar
        return [SensorReading(event.kind, due_ns, data)]

    def close(self) -> None:
        self._events = None
        self._pending = None

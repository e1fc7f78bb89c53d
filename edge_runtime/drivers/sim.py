"""The ``sim`` driver: the synthetic world live, camera and radar from one source, on the monotonic
clock.

The world is built from the ``[camera]`` section (size, field of view, height, pitch), so the
calibration it exposes (``calibration``) is the one perception must use, and the configured
mounting agrees with it by construction. Scenes run ``scene_s`` seconds each, then the next scene
starts; the world's clock is real time from ``open()``.

The two sensors do not wait on each other, as real ones do not. A radar frame is a few hundred
points (milliseconds to make): it is made ahead of its due time and delivered at it, so the radar
keeps ``radar_hz`` however slowly the camera renders. The camera renders in a thread of its own;
on a machine too busy for ``camera_hz`` it renders the frame due when the rendering is expected
to end and skips the ticks before it (``camera_ticks_skipped``), as a camera delivers fewer
frames rather than older ones; a rendered frame the reader never took is ``dropped_camera``.
A radar frame read after a stall of this process is the newest one due, with the ticks before it
skipped (``radar_ticks_skipped``), not a burst of stale frames.
A frame is stamped at its due time, or when it was ready if that is more than
``LATE_TOLERANCE_NS`` later (``late_camera_frames``, ``late_radar_frames``), so no frame is ever
stamped before it existed and a sensor's capture-to-publication latency never includes the
simulator's own lag.
"""

from __future__ import annotations

import math
import threading
import time

from edge_runtime.config import CameraConfig
from edge_runtime.drivers.base import SensorReading
from edge_runtime.synth.world import LiveScene, SynthConfig, SyntheticWorld, ticks_before
from edge_runtime.waterscenes.schema import Calibration, RadarPoints

LATE_TOLERANCE_NS = 5_000_000  # later than this past its due time: stamped when it was ready
RENDER_SMOOTHING = 0.3  # weight of the newest render time in the expected one


def world_for(section: CameraConfig) -> SyntheticWorld:
    """The synthetic world a ``[camera]`` section describes (also for tests and benchmarks)."""
    options = section.sim
    return SyntheticWorld(SynthConfig(
        width=section.width, height=section.height, seed=options.seed,
        conditions=tuple(options.conditions) or None, camera_hz=options.camera_hz, radar_hz=options.radar_hz,
        hfov_deg=section.hfov_deg, camera_height_m=section.height_m, camera_pitch_deg=section.pitch_deg,
        max_objects=options.max_objects,
    ))


class _Ticks:
    """One sensor's frame times (``phase_s + n / hz`` within each scene) over consecutive scenes,
    numbered from the first scene's first frame: tick ``g`` is frame ``g % per_scene`` of scene
    ``g // per_scene``."""

    def __init__(self, phase_s: float, hz: float, per_scene: int, scene_s: float) -> None:
        self.phase_s, self.hz, self.per_scene, self.scene_s = phase_s, hz, per_scene, scene_s

    def frame(self, tick: int) -> tuple[int, int]:
        """(scene offset, frame in the scene) of a tick."""
        return divmod(tick, self.per_scene)

    def seconds(self, tick: int) -> float:
        """World seconds since ``open()`` of a tick."""
        scene, frame = self.frame(tick)
        return scene * self.scene_s + self.phase_s + frame / self.hz

    def at_or_after(self, seconds: float) -> int:
        """The first tick at or after world second ``seconds``."""
        scene = max(0, math.floor(seconds / self.scene_s))
        frame = ticks_before(seconds - scene * self.scene_s, self.phase_s, self.hz)
        return scene * self.per_scene + frame  # a frame past the scene's last is the next scene's first


class SimSource:
    """``Source`` (drivers/base.py) over the world's ``LiveScene`` frames."""

    def __init__(self, section: CameraConfig) -> None:
        self.options = section.sim
        self.world = world_for(section)
        self.calibration: Calibration = self.world.calib
        self.counters: dict[str, int] = {"scenes": 0, "camera_ticks_skipped": 0, "late_camera_frames": 0,
                                         "radar_ticks_skipped": 0, "late_radar_frames": 0, "dropped_camera": 0}
        self.name = f"scene {self.options.scene}"
        self._scenes: dict[int, LiveScene] = {}
        self._scenes_lock = threading.Lock()
        self._ready = threading.Condition()
        self._image: SensorReading | None = None
        self._failure: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._anchor_ns = 0
        self._radar_tick = 0
        self._radar: tuple[int, RadarPoints] | None = None  # (due ns, points) of the next radar frame

    @classmethod
    def from_config(cls, camera: CameraConfig) -> "SimSource":
        """The source of a ``[camera]`` section with driver = "sim" (it delivers the radar too)."""
        return cls(camera)

    def _scene(self, offset: int) -> LiveScene:
        """The live scene ``offset`` scenes after the configured one (the last two are kept)."""
        with self._scenes_lock:
            if offset not in self._scenes:
                self._scenes[offset] = self.world.live(self.options.scene_s, scene=self.options.scene + offset)
                for old in [k for k in self._scenes if k < offset - 1]:
                    del self._scenes[old]
                self.counters["scenes"] += 1
                self.name = f"scene {self.options.scene + offset}"
            return self._scenes[offset]

    def open(self) -> None:
        first, options = self._scene(0), self.options
        self._camera_ticks = _Ticks(0.0, options.camera_hz, first.camera_frames, first.duration_s)
        self._radar_ticks = _Ticks(first.radar_time(0), options.radar_hz, first.radar_frames, first.duration_s)
        self._anchor_ns = time.monotonic_ns()
        self._radar_tick, self._radar, self._image, self._failure = 0, None, None, None
        self._stop.clear()
        self._thread = threading.Thread(target=self._render_camera, name="sim camera", daemon=True)
        self._thread.start()

    def _due_ns(self, ticks: _Ticks, tick: int) -> int:
        return self._anchor_ns + round(ticks.seconds(tick) * 1e9)

    def _stamp(self, kind: str, due_ns: int) -> int:
        """A frame due at ``due_ns`` and ready now: its due time, or now when that is much later
        (each counter has one writer: the camera's is the render thread's)."""
        now = time.monotonic_ns()
        if now - due_ns <= LATE_TOLERANCE_NS:
            return due_ns
        self.counters[f"late_{kind}_frames"] += 1
        return now

    def _render_camera(self) -> None:
        ticks = self._camera_ticks
        render_s, last = 0.0, -1
        try:
            while not self._stop.is_set():
                now_s = (time.monotonic_ns() - self._anchor_ns) / 1e9
                tick = max(last + 1, ticks.at_or_after(now_s + render_s - LATE_TOLERANCE_NS / 1e9))
                self.counters["camera_ticks_skipped"] += tick - last - 1
                started = time.perf_counter()
                scene, frame = ticks.frame(tick)
                image = self._scene(scene).image(frame)
                took = time.perf_counter() - started
                render_s = took if last < 0 else (1 - RENDER_SMOOTHING) * render_s + RENDER_SMOOTHING * took
                last = tick
                due_ns = self._due_ns(ticks, tick)
                if self._stop.wait(max(0.0, (due_ns - time.monotonic_ns()) / 1e9)):
                    return
                with self._ready:
                    if self._image is not None:  # the reader did not take the last one: it is lost
                        self.counters["dropped_camera"] += 1
                    self._image = SensorReading("camera", self._stamp("camera", due_ns), image)
                    self._ready.notify_all()
        except BaseException as error:  # a bug in the world: read() raises it in the driver process
            with self._ready:
                self._failure = error
                self._ready.notify_all()

    def read(self, timeout_s: float) -> list[SensorReading]:
        """The camera frame rendered since the last read and the radar frame now due, waiting up to
        ``timeout_s`` for either; [] if neither came."""
        if self._thread is None:
            raise RuntimeError("SimSource.read before open")  # a programming error, not a lost device
        if self._radar is None:
            # after a stall (a busy machine starving this process) the newest due frame, not a burst
            now_s = (time.monotonic_ns() - self._anchor_ns) / 1e9
            newest_due = self._radar_ticks.at_or_after(now_s + 1e-9) - 1
            if newest_due > self._radar_tick:
                self.counters["radar_ticks_skipped"] += newest_due - self._radar_tick
                self._radar_tick = newest_due
            scene, frame = self._radar_ticks.frame(self._radar_tick)
            self._radar = (self._due_ns(self._radar_ticks, self._radar_tick), self._scene(scene).radar(frame))
        due_ns = self._radar[0]
        until_ns = min(due_ns, time.monotonic_ns() + int(timeout_s * 1e9))
        readings = []
        with self._ready:
            self._ready.wait_for(lambda: self._image is not None or self._failure is not None,
                                 max(0.0, (until_ns - time.monotonic_ns()) / 1e9))
            if self._failure is not None:
                raise self._failure
            if self._image is not None:
                readings.append(self._image)
                self._image = None
        if time.monotonic_ns() >= due_ns:
            readings.append(SensorReading("radar", self._stamp("radar", due_ns), self._radar[1]))
            self._radar, self._radar_tick = None, self._radar_tick + 1
        return readings

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None
        self._radar, self._image = None, None

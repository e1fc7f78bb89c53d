"""The synthetic sensor world: the stand-in for the real camera, the real 4D radar and the real
WaterScenes dataset.

- ``frame(i)`` is an independent labelled scene (camera and radar at the same instant), the same
  for the same (seed, i) whatever else was generated before.
- ``sequence(d)`` is a live, time-consistent stream: camera events at ``camera_hz`` and radar
  events at ``radar_hz``, each with its own clock, objects moving smoothly.

Every random draw comes from a generator seeded by (seed, frame or scene, stream), so the scene,
the radar and the rendering noise never depend on each other's number of draws: the same scene
under other conditions gives the same layout and the same radar returns (except rain clutter).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import numpy as np

from edge_runtime.synth.camera import CameraRig
from edge_runtime.synth.conditions import Conditions, parse_condition_names, sample_conditions
from edge_runtime.synth.effects import NoiseTile, apply_conditions, look_for, sun_pixel
from edge_runtime.synth.radar import RadarSpec, accumulate, keep_in_boxes, measure
from edge_runtime.synth.render import MAX_OBJECTS, Rendered, render
from edge_runtime.synth.scene import Scene, sample_scene
from edge_runtime.waterscenes.schema import Calibration, RadarPoints, Sample

ACCUMULATED_FRAMES = (3, 5)
START_TIME = 1_664_246_698.0  # Unix seconds of frame 0 (the pre-release ids were such stamps)
FRAME_SPACING_S = 60.0  # independent frames are stamped a minute apart
# generator streams; never 0 as the last key element: SeedSequence ignores trailing zeros
_CONDITIONS, _SCENE, _RENDER, _RADAR, _RAIN, _NOISE_TILE = range(1, 7)
_SEQUENCE = 1 << 20  # sequence scenes are seeded apart from frame indices


@dataclass
class SynthConfig:
    """What the world looks like; the camera and radar mounting give ``Calibration``."""

    width: int = 1920
    height: int = 1080
    seed: int = 0
    conditions: tuple[str, ...] | None = None  # allowed names (conditions.CONDITION_NAMES); None = natural mix
    camera_hz: float = 30.0
    radar_hz: float = 15.0
    hfov_deg: float = 64.0
    camera_height_m: float = 1.4
    camera_pitch_deg: float = 2.0
    radar_offset_m: tuple[float, float, float] = (0.05, 0.18, 0.10)
    max_objects: int = 10  # floating objects per scene (piers come on top)
    radar: RadarSpec = RadarSpec()

    def __post_init__(self) -> None:
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if not (self.camera_hz > 0 and self.radar_hz > 0):
            raise ValueError(f"camera_hz and radar_hz must be positive, got {self.camera_hz} and {self.radar_hz}")
        if not 0 <= self.max_objects <= MAX_OBJECTS - 4:
            raise ValueError(f"max_objects must be 0..{MAX_OBJECTS - 4}, got {self.max_objects}")
        if isinstance(self.conditions, str):
            raise ValueError("conditions must be a tuple of names, e.g. ('night', 'fog'), not one string")
        parse_condition_names(self.conditions)  # fail here, with the list of valid names


@dataclass
class SensorEvent:
    """One delivery of one sensor in a sequence: a camera image (with its labels) or a radar frame."""

    kind: Literal["camera", "radar"]
    timestamp: float
    sequence: int  # per-sensor frame counter
    image: np.ndarray | None
    radar: RadarPoints | None
    sample: Sample | None  # camera events: the frame's full labels (replay, ground truth)


class SyntheticWorld:
    """Independent labelled frames (``frame``) and live sensor streams (``sequence``)."""

    def __init__(self, config: SynthConfig) -> None:
        self.config = config
        self.rig = CameraRig(config.width, config.height, config.hfov_deg, config.camera_height_m,
                             config.camera_pitch_deg, config.radar_offset_m)
        self.calib = self.rig.calibration()
        self._allowed = parse_condition_names(config.conditions)
        self._noise: NoiseTile | None = None

    def _rng(self, *key: int) -> np.random.Generator:
        return np.random.default_rng([self.config.seed, *key])

    @property
    def noise(self) -> NoiseTile:
        if self._noise is None:
            tile_rng = self._rng(_NOISE_TILE, _NOISE_TILE, _NOISE_TILE)
            self._noise = NoiseTile(self.config.width, self.config.height, tile_rng)
        return self._noise

    def _scene(self, key: int, duration_s: float) -> tuple[Conditions, Scene]:
        conditions = sample_conditions(self._rng(key, _CONDITIONS), self._allowed)
        scene = sample_scene(self._rng(key, _SCENE), conditions, self.rig, self.config.max_objects, duration_s)
        return conditions, scene

    def _radar(self, key: int, scene: Scene, conditions: Conditions, j: int, t0: float) -> RadarPoints:
        """Radar frame ``j`` of a scene (j < 0: before the start), deterministic in (key, j)."""
        t = self._radar_time(j, key)
        offset = j + (1 << 16)
        return measure(scene, t, t0 + t, self.rig, self.calib, self.config.radar, self._rng(key, _RADAR, offset),
                       conditions.rain, self._rng(key, _RAIN, offset))

    def _radar_time(self, j: int, key: int) -> float:
        # a frame's radar is in step with its camera; a sequence's radar clock runs offset from the camera's
        phase = 0.0 if key < _SEQUENCE else 0.37 / self.config.radar_hz
        return phase + j / self.config.radar_hz

    def _image(self, scene: Scene, conditions: Conditions, t: float, render_key: tuple[int, ...]
               ) -> tuple[Rendered, np.ndarray]:
        """The rendered scene at ``t`` and the camera image of it (weather, light, lens, noise)."""
        look = look_for(conditions)
        rendered = render(scene, t, self.rig, self.calib, look)
        image = apply_conditions(rendered, conditions, look, scene.droplets, sun_pixel(scene.sun_direction, self.rig),
                                 t, self.noise, self._rng(*render_key))
        return rendered, image

    def _sample(self, key: int, frame_id: str, scene: Scene, conditions: Conditions, t: float, t0: float,
                render_key: tuple[int, ...], radar_j: int, history: dict[int, RadarPoints]) -> Sample:
        rendered, image = self._image(scene, conditions, t, render_key)
        for j in range(radar_j - max(ACCUMULATED_FRAMES) + 1, radar_j + 1):
            if j not in history:
                history[j] = self._radar(key, scene, conditions, j, t0)
        current = history[radar_j]
        if self._radar_time(radar_j, key) == t:  # in step with the image: labels must agree with the boxes
            current = keep_in_boxes(current, rendered.instance_boxes(), self.rig.width, self.rig.height)
        accumulated = {}
        for count in ACCUMULATED_FRAMES:
            js = list(range(radar_j, radar_j - count, -1))
            frames = [current] + [history[j] for j in js[1:]]
            accumulated[count] = accumulate(frames, [self._radar_time(j, key) for j in js], scene, self.rig, self.calib)
        return Sample(
            frame_id=frame_id, image=image, radar=current, boxes=rendered.boxes(), timestamp=t0 + t,
            calib=Calibration(self.calib.T_camera_radar.copy(), self.calib.P.copy()),  # each frame owns its arrays
            semantic=rendered.semantic(), free_space=rendered.free_space(), waterline=rendered.waterline(),
            radar_accumulated=accumulated, conditions=conditions.record(),
        )

    def frame(self, index: int) -> Sample:
        """An independent random scene, deterministic in (seed, index); id ``f"{index + 1:05d}"``."""
        if index < 0 or index >= _SEQUENCE:
            raise ValueError(f"frame index must be 0..{_SEQUENCE - 1}, got {index}")
        conditions, scene = self._scene(index, duration_s=0.5)
        t0 = START_TIME + index * FRAME_SPACING_S
        return self._sample(index, f"{index + 1:05d}", scene, conditions, 0.0, t0, (index, _RENDER), 0, {})

    def live(self, duration_s: float, scene: int = 0) -> "LiveScene":
        """One scene of ``sequence`` frame by frame, for a live source that picks which frames to
        make (the sim driver: radar on its own clock, the camera rendering what it has time for)."""
        if not duration_s > 0:
            raise ValueError(f"duration_s must be positive, got {duration_s}")
        if not 0 <= scene < _SEQUENCE:
            raise ValueError(f"scene must be 0..{_SEQUENCE - 1}, got {scene}")
        key = _SEQUENCE + scene
        conditions, world_scene = self._scene(key, duration_s)
        return LiveScene(self, key, conditions, world_scene, START_TIME + scene * 3600.0, duration_s)

    def sequence(self, duration_s: float, scene: int = 0) -> Iterator[SensorEvent]:
        """Time-ordered camera and radar events over ``duration_s`` seconds of one scene
        (``scene`` picks which; the same scene number gives the same stream).

        A camera event's ``sample`` pairs the image with the newest radar frame before it (and its
        3- and 5-frame accumulation), as a recording would; unlike ``frame()`` the two are not
        taken at the same instant, so moving objects' returns may sit a little off their boxes.
        ``live()`` gives the same images and radar frames one at a time, without the labels."""
        live = self.live(duration_s, scene)
        key, world_scene, conditions, t0 = live.key, live.scene, live.conditions, live.t0
        camera = [(live.camera_time(k), 0, k) for k in range(live.camera_frames)]
        radar = [(live.radar_time(j), 1, j) for j in range(live.radar_frames)]
        history: dict[int, RadarPoints] = {}
        for t, kind, k in sorted(camera + radar):
            if kind == 1:
                if k not in history:
                    history[k] = live.radar(k)
                yield SensorEvent("radar", t0 + t, k, None, history[k], None)
                for old in [j for j in history if j < k - max(ACCUMULATED_FRAMES)]:
                    del history[old]
            else:
                latest = math.floor(round((t - self._radar_time(0, key)) * self.config.radar_hz, 9))
                sample = self._sample(key, f"{t0 + t:.5f}", world_scene, conditions, t, t0, (key, _RENDER, k + 1),
                                      latest, history)
                yield SensorEvent("camera", t0 + t, k, sample.image, None, sample)


@dataclass
class LiveScene:
    """The sensors of one ``sequence`` scene, any frame on demand: camera frame ``k`` at
    ``k / camera_hz``, radar frame ``j`` at ``radar_time(j)`` seconds into the scene."""

    world: SyntheticWorld
    key: int
    conditions: Conditions
    scene: Scene
    t0: float  # Unix seconds of the scene's start
    duration_s: float

    @property
    def camera_frames(self) -> int:
        return ticks_before(self.duration_s, 0.0, self.world.config.camera_hz)

    @property
    def radar_frames(self) -> int:
        return ticks_before(self.duration_s, self.radar_time(0), self.world.config.radar_hz)

    def camera_time(self, k: int) -> float:
        return k / self.world.config.camera_hz

    def radar_time(self, j: int) -> float:
        return self.world._radar_time(j, self.key)

    def image(self, k: int) -> np.ndarray:
        """Camera frame ``k``: the image only (about a tenth of a labelled 640x360 frame's time)."""
        return self.world._image(self.scene, self.conditions, self.camera_time(k), (self.key, _RENDER, k + 1))[1]

    def radar(self, j: int) -> RadarPoints:
        """Radar frame ``j`` (a few milliseconds: it never needs the image)."""
        return self.world._radar(self.key, self.scene, self.conditions, j, self.t0)


def ticks_before(duration_s: float, phase_s: float, hz: float) -> int:
    """How many of the times ``phase_s + n / hz`` (n = 0, 1, ...) fall before ``duration_s``: also
    the index of the first at or after it (the rounding keeps a time that lies on a tick on it)."""
    return max(0, math.ceil(round((duration_s - phase_s) * hz, 9)))

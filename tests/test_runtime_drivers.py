"""The driver registry builds every configured source from its section; sources pace recorded and
simulated events to the clock (the sim source: the synthetic world in real time)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from edge_runtime.config import config_from_toml
from edge_runtime.drivers import DRIVERS, build_source
from edge_runtime.drivers.base import wait_until_due
from edge_runtime.drivers.camera import OpenCvCamera
from edge_runtime.drivers.radar_csv import RadarCsvReplay
from edge_runtime.drivers.sim import LATE_TOLERANCE_NS, world_for
from edge_runtime.synth.world import START_TIME
from edge_runtime.waterscenes.schema import RadarPoints

SECTIONS = {
    "sim": ("camera", '[camera]\ndriver = "sim"\n'),
    "replay": ("camera", '[camera]\ndriver = "replay"\n[radar]\ndriver = "replay"\n[camera.replay]\npath = "/x"\n'),
    "mcap": ("camera", '[camera]\ndriver = "mcap"\n[radar]\ndriver = "mcap"\n[camera.mcap]\npath = "/x.mcap"\n'),
    "opencv": ("camera", '[camera]\ndriver = "opencv"\n[radar]\ndriver = "none"\n'),
    "radar_csv": ("radar", '[camera]\ndriver = "opencv"\n[radar]\ndriver = "radar_csv"\n[radar.radar_csv]\npath = "/x"\n'),
    "ti_mmwave": ("radar", '[camera]\ndriver = "opencv"\n[radar]\ndriver = "ti_mmwave"\n'),
    "ars548": ("radar", '[camera]\ndriver = "opencv"\n[radar]\ndriver = "ars548"\n'),
}


@pytest.mark.parametrize("driver", sorted(DRIVERS))
def test_every_driver_name_builds_a_source(driver: str) -> None:
    kind, text = SECTIONS[driver]
    source = build_source(getattr(config_from_toml(text), kind))
    assert isinstance(source.counters, dict)
    assert all(callable(getattr(source, method)) for method in ("open", "read", "close"))


def test_the_registry_builds_each_source_from_its_section_with_every_option() -> None:
    camera = build_source(config_from_toml(
        '[camera]\ndriver = "opencv"\n[camera.opencv]\nsource = "clip.avi"\nfps = 12.0\nloop = true\n'
        '[radar]\ndriver = "none"\n').camera)
    assert type(camera) is OpenCvCamera and (camera.fps, camera.loop) == (12.0, True)
    radar = build_source(config_from_toml(
        '[camera]\ndriver = "opencv"\n[radar]\ndriver = "radar_csv"\n'
        '[radar.radar_csv]\npath = "/x"\nspeed = 2.0\nloop = false\nmax_gap_s = 3.5\n').radar)
    assert type(radar) is RadarCsvReplay and (radar.speed, radar.loop, radar.max_gap_s) == (2.0, False, 3.5)


def test_wait_until_due_sleeps_to_the_due_time_and_says_how_late() -> None:
    due = time.monotonic_ns() + 30_000_000
    assert wait_until_due(due, 5.0) == 0 and time.monotonic_ns() >= due  # due within the read: waited for
    start = time.monotonic()
    assert wait_until_due(time.monotonic_ns() + 60_000_000_000, 0.02) is None  # not due: the read times out
    assert 0.02 <= time.monotonic() - start < 5.0
    overdue = wait_until_due(time.monotonic_ns() - 40_000_000, 5.0)
    assert overdue is not None and 40_000_000 <= overdue < 5_000_000_000  # at once, with its lateness


def test_unknown_driver_is_refused() -> None:
    section = config_from_toml('[camera]\ndriver = "none"\n[radar]\ndriver = "none"\n').camera
    with pytest.raises(ValueError, match="driver 'none' has no source; known drivers: sim, replay"):
        build_source(section)


def _read_sim(text: str, seconds: float) -> tuple[list, list, dict[str, int]]:
    """Camera and radar readings of a sim source over ``seconds`` of reading, and its counters."""
    source = build_source(config_from_toml(text).camera)
    source.open()
    readings = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        readings += source.read(0.05)
    source.close()
    assert all(r.capture_mono_ns <= time.monotonic_ns() for r in readings)  # never stamped in the future
    return [r for r in readings if r.kind == "camera"], [r for r in readings if r.kind == "radar"], source.counters


def test_sim_source_is_paced_by_the_world_clock() -> None:
    text = '[camera]\nwidth = 96\nheight = 54\n[camera.sim]\ncamera_hz = 20.0\nradar_hz = 10.0\n'
    config = config_from_toml(text)
    assert np.array_equal(build_source(config.camera).calibration.P, world_for(config.camera).calib.P)
    camera, radar, counters = _read_sim(text, 1.0)
    assert 3 <= len(camera) <= 21 and 3 <= len(radar) <= 11  # the world runs in real time, never faster
    assert all(r.data.shape == (54, 96, 3) for r in camera) and all(isinstance(r.data, RadarPoints) for r in radar)
    late = sum(counters[name] for name in ("late_camera_frames", "late_radar_frames", "camera_ticks_skipped",
                                            "radar_ticks_skipped"))
    for stream, period in ((camera, 0.05), (radar, 0.1)):
        gaps = np.diff([r.capture_mono_ns for r in stream]) / 1e9
        assert np.all(gaps > 0), gaps
        if late == 0:  # kept up (an unloaded machine): exactly its clock; a late frame is stamped when ready
            assert np.allclose(gaps, period, atol=0.001), gaps


def test_sim_radar_keeps_its_rate_while_the_camera_renders_slowly() -> None:
    """The radar is a few hundred points: it must not wait for a camera image that takes longer
    than a radar period to render (it did, and perception saw the radar lost on a busy machine)."""
    camera, radar, counters = _read_sim(
        '[camera]\nwidth = 1920\nheight = 1080\n[camera.sim]\ncamera_hz = 30.0\nradar_hz = 30.0\n', 3.0)
    assert counters["camera_ticks_skipped"] > 0  # full HD takes longer than 33 ms to render
    assert len(radar) > 2 * len(camera), (len(radar), len(camera))  # tied to the camera it was about one to one


def test_sim_source_runs_scene_after_scene_without_a_gap() -> None:
    camera, radar, counters = _read_sim(
        '[camera]\nwidth = 96\nheight = 54\n[camera.sim]\ncamera_hz = 20.0\nradar_hz = 10.0\nscene_s = 0.3\n', 1.2)
    assert counters["scenes"] >= 3
    scene_starts = {round((r.data["timestamp"][0] - START_TIME) / 3600) for r in radar}
    assert len(scene_starts) >= 3  # each scene stamps its points from its own start
    gaps = np.diff([r.capture_mono_ns for r in radar]) / 1e9
    assert np.all(gaps > 0), gaps  # none twice


def test_sim_source_read_slower_than_its_clock_stamps_frames_when_they_are_ready() -> None:
    """A reader slower than the world's clock gets each radar frame stamped when it became
    available, not at its long-past due time; camera frames it never saw are counted (lost when
    rendered and replaced, skipped when never rendered)."""
    source = build_source(config_from_toml(
        '[camera]\nwidth = 96\nheight = 54\n[camera.sim]\ncamera_hz = 20.0\nradar_hz = 10.0\n').camera)
    source.open()
    staleness_ms = []
    for _ in range(8):
        readings = source.read(1.0)
        returned_ns = time.monotonic_ns()
        staleness_ms += [(returned_ns - r.capture_mono_ns) / 1e6 for r in readings if r.kind == "radar"]
        time.sleep(0.15)  # longer than a radar period: every radar frame is late
    source.close()
    assert len(staleness_ms) >= 4 and source.counters["late_radar_frames"] >= 4
    assert max(staleness_ms) <= LATE_TOLERANCE_NS / 1e6 + 20, staleness_ms
    assert source.counters["dropped_camera"] + source.counters["camera_ticks_skipped"] > 0

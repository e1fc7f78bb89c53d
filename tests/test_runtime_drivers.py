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
from edge_runtime.waterscenes.schema import RadarPoints

SECTIONS = {
    "sim": ("camera", '[camera]\ndriver = "sim"\n'),
    "replay": ("camera", '[camera]\ndriver = "replay"\n[radar]\ndriver = "replay"\n[camera.replay]\npath = "/x"\n'),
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


def test_sim_source_is_paced_by_the_world_clock() -> None:
    config = config_from_toml('[camera]\nwidth = 96\nheight = 54\n[camera.sim]\ncamera_hz = 20.0\nradar_hz = 10.0\n')
    source = build_source(config.camera)
    assert np.array_equal(source.calibration.P, world_for(config.camera).calib.P)  # what perception must use
    source.open()
    readings = []
    deadline = time.monotonic() + 60
    while sum(r.kind == "camera" for r in readings) < 10 and time.monotonic() < deadline:
        readings += source.read(0.05)
    source.close()
    camera = [r for r in readings if r.kind == "camera"]
    radar = [r for r in readings if r.kind == "radar"]
    assert len(camera) == 10 and 4 <= len(radar) <= 6  # radar at half the camera rate, interleaved
    assert all(r.data.shape == (54, 96, 3) for r in camera) and all(isinstance(r.data, RadarPoints) for r in radar)
    gaps = np.diff([r.capture_mono_ns for r in camera]) / 1e9
    assert np.all(gaps >= 0.0495), gaps  # never faster than the world's clock
    if source.counters["late_resyncs"] == 0:  # rendering kept up (an unloaded machine): exactly its clock
        assert np.allclose(gaps, 0.05, atol=0.001), gaps
    assert all(r.capture_mono_ns <= time.monotonic_ns() for r in readings)  # never stamped in the future


def test_sim_source_that_falls_behind_stamps_frames_when_they_are_ready() -> None:
    """A reader slower than the world's clock (as rendering on a busy machine is) gets every event at
    once, stamped when it became available, not at its long-past due time."""
    config = config_from_toml('[camera]\nwidth = 96\nheight = 54\n[camera.sim]\ncamera_hz = 20.0\nradar_hz = 10.0\n')
    source = build_source(config.camera)
    source.open()
    staleness_ms, captures = [], []
    for _ in range(8):
        readings = source.read(1.0)
        returned_ns = time.monotonic_ns()
        staleness_ms += [(returned_ns - r.capture_mono_ns) / 1e6 for r in readings]
        captures += [r.capture_mono_ns for r in readings]
        time.sleep(0.08)  # 30 to 55 ms behind the next event, less than a radar period
    source.close()
    assert len(staleness_ms) == 8 and source.counters["late_resyncs"] >= 6
    assert max(staleness_ms) <= LATE_TOLERANCE_NS / 1e6 + 20, staleness_ms  # was up to a radar period (100 ms)
    assert np.all(np.diff(captures) > 0)  # still in order

"""The driver registry builds every configured source; the sim source paces the synthetic world in real time."""

from __future__ import annotations

import time

import numpy as np
import pytest

from edge_runtime.config import config_from_toml
from edge_runtime.drivers import DRIVERS, build_source
from edge_runtime.drivers.sim import world_for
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

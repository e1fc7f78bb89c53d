"""Sensor sources by driver name: ``build_source(config.camera)`` / ``build_source(config.radar)``.

Each driver module is imported only when its driver is configured, so a vessel without a serial
radar never imports pyserial and a broken optional driver cannot stop the others. The generic
driver process (``drivers.process``) opens, reads, stamps and reconnects whatever source it gets.
"""

from __future__ import annotations

from collections.abc import Callable

from edge_runtime.config import CameraConfig, RadarConfig
from edge_runtime.drivers.base import SensorReading, Source, SourceError

__all__ = ["DRIVERS", "SensorReading", "Source", "SourceError", "build_source"]


def _sim(section: CameraConfig) -> Source:
    from edge_runtime.drivers.sim import SimSource

    return SimSource(section)


def _replay(section: CameraConfig) -> Source:
    from edge_runtime.drivers.replay import ReplaySource

    return ReplaySource(section)


def _opencv(section: CameraConfig) -> Source:
    from edge_runtime.drivers.camera import OpenCvCamera

    options = section.opencv
    return OpenCvCamera(options.source, section.width, section.height, options.fps, options.backend,
                        options.buffer_size, options.loop)


def _radar_csv(section: RadarConfig) -> Source:
    from edge_runtime.drivers.radar_csv import RadarCsvReplay

    options = section.radar_csv
    return RadarCsvReplay(options.path, options.speed, options.loop, options.max_gap_s)


def _ti_mmwave(section: RadarConfig) -> Source:
    from edge_runtime.drivers.ti_mmwave import TiMmwaveSerial

    options = section.ti_mmwave
    return TiMmwaveSerial(options.port, options.baud, options.silence_timeout_s)


def _ars548(section: RadarConfig) -> Source:
    from edge_runtime.drivers.ars548 import Ars548Udp

    options = section.ars548
    return Ars548Udp(options.address, options.port, options.interface, options.silence_timeout_s)


# driver name -> factory taking the [camera] or [radar] section (sim and replay: the [camera] one,
# whose source delivers the radar too)
DRIVERS: dict[str, Callable[..., Source]] = {
    "sim": _sim,
    "replay": _replay,
    "opencv": _opencv,
    "radar_csv": _radar_csv,
    "ti_mmwave": _ti_mmwave,
    "ars548": _ars548,
}


def build_source(section: CameraConfig | RadarConfig) -> Source:
    """The source of a configured section (its ``driver`` names it; "none" has no source)."""
    if section.driver not in DRIVERS:
        raise ValueError(f"driver {section.driver!r} has no source; known drivers: {', '.join(DRIVERS)}")
    return DRIVERS[section.driver](section)

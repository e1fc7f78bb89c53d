"""Sensor sources by driver name: ``build_source(config.camera)`` / ``build_source(config.radar)``.

Each driver module is imported only when its driver is configured, so a vessel without a serial
radar never imports pyserial and a broken optional driver cannot stop the others. Every source
builds itself from its section (``Source.from_config``), so the options it reads are listed once,
next to what uses them. The generic driver process (``drivers.process``) opens, reads, stamps and
reconnects whatever source it gets.
"""

from __future__ import annotations

from importlib import import_module

from edge_runtime.config import CameraConfig, RadarConfig
from edge_runtime.drivers.base import SensorReading, Source, SourceError

__all__ = ["DRIVERS", "SensorReading", "Source", "SourceError", "build_source"]

# driver name -> (module, source class), built from the [camera] or [radar] section (sim and replay:
# the [camera] one, whose source delivers the radar too)
DRIVERS: dict[str, tuple[str, str]] = {
    "sim": ("edge_runtime.drivers.sim", "SimSource"),
    "replay": ("edge_runtime.drivers.replay", "ReplaySource"),
    "mcap": ("edge_runtime.drivers.mcap", "McapSource"),
    "opencv": ("edge_runtime.drivers.camera", "OpenCvCamera"),
    "radar_csv": ("edge_runtime.drivers.radar_csv", "RadarCsvReplay"),
    "ti_mmwave": ("edge_runtime.drivers.ti_mmwave", "TiMmwaveSerial"),
    "ars548": ("edge_runtime.drivers.ars548", "Ars548Udp"),
}


def build_source(section: CameraConfig | RadarConfig) -> Source:
    """The source of a configured section (its ``driver`` names it; "none" has no source)."""
    if section.driver not in DRIVERS:
        raise ValueError(f"driver {section.driver!r} has no source; known drivers: {', '.join(DRIVERS)}")
    module, name = DRIVERS[section.driver]
    return getattr(import_module(module), name).from_config(section)

"""THE process table: every process the runtime may run, its entry function, whether the
runtime is useless without it (critical), and the configuration it runs under.

Each entry is ``main(config: RuntimeConfig, instance: str, name: str) -> None``, started with the
``spawn`` method by the supervisor (zenoh is not fork-safe), returning once
``edge_runtime.runtime.lifecycle.stop_requested()`` turns true. A non-critical process down makes
the runtime "degraded"; a critical one down makes it "failed". Both are restarted with back-off.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

from edge_runtime.config import COMBINED_DRIVERS, RuntimeConfig
from edge_runtime.runtime import streams
from edge_runtime.runtime.streams import Stream

Entry = Callable[[RuntimeConfig, str, str], None]


@dataclass(frozen=True)
class ProcessSpec:
    name: str
    entry: str  # "module:function"
    critical: bool
    enabled: Callable[[RuntimeConfig], bool]

    @property
    def reads(self) -> tuple[Stream, ...]:
        """The shared-memory streams it reads (runtime/streams.py lists readers and writers)."""
        return streams.reads(self.name)

    @property
    def writes(self) -> tuple[Stream, ...]:
        return streams.writes(self.name)


def _combined_sensors(config: RuntimeConfig) -> bool:
    return config.camera.driver in COMBINED_DRIVERS


PROCESSES: tuple[ProcessSpec, ...] = (
    # sim and replay deliver camera and radar from one source, in one process
    ProcessSpec("sensors", "edge_runtime.drivers.process:main", True, _combined_sensors),
    ProcessSpec("camera", "edge_runtime.drivers.process:main", True,
                lambda c: c.camera.driver != "none" and not _combined_sensors(c)),
    ProcessSpec("radar", "edge_runtime.drivers.process:main", False,
                lambda c: c.radar.driver != "none" and c.radar.driver not in COMBINED_DRIVERS),
    ProcessSpec("perception", "edge_runtime.perception.process:main", True, lambda c: True),
    ProcessSpec("publisher", "edge_runtime.outputs.publisher:main", True, lambda c: True),
    ProcessSpec("mavlink", "edge_runtime.mavlink.bridge:main", False, lambda c: c.mavlink.enabled),
    # the embedded default's stand-in autopilot on the loopback (config refuses it on any other address)
    ProcessSpec("sim_autopilot", "edge_runtime.mavlink.sim_autopilot:main", False,
                lambda c: c.mavlink.enabled and c.mavlink.sim_autopilot),
    # views and records of what the others publish: they only subscribe, perception never waits for them
    ProcessSpec("dashboard", "edge_runtime.dashboards.process:main", False, lambda c: c.dashboard.enabled),
    ProcessSpec("recorder", "edge_runtime.recording.recorder:main", False, lambda c: c.recorder.enabled),
)


def enabled_processes(config: RuntimeConfig, table: tuple[ProcessSpec, ...] = PROCESSES) -> list[ProcessSpec]:
    return [spec for spec in table if spec.enabled(config)]


def resolve_entry(entry: str) -> Entry:
    """Import ``"module:function"``; a clear error when either part is missing."""
    module_name, _, function_name = entry.partition(":")
    if not module_name or not function_name:
        raise ValueError(f"process entry {entry!r} must be 'module:function'")
    module = importlib.import_module(module_name)
    try:
        return getattr(module, function_name)
    except AttributeError:
        raise ImportError(f"process entry {entry!r}: module {module_name} has no function {function_name}") from None

"""The health record every process writes into its ``health-<process>`` stream (runtime/health.py
writes and reads them; the supervisor, the publisher, ``usv-edge run`` and the benchmarks read them).

JSON with every field present; the decoder is as strict as the zenoh decoders: a missing or
mistyped field is a ``MessageError`` naming it, never a default read with a fallback.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from edge_runtime.interfaces.messages import COMPONENT_STATES, _dump, _Fields, _load


@dataclass(frozen=True)
class HealthRecord:
    """What one process last said about itself."""

    name: str
    state: str  # COMPONENT_STATES: starting, ok, degraded, failed
    reason: str = ""  # what is wrong, in words a person can act on
    pid: int | None = None  # None: the process is not running (the supervisor saw it end)
    alive_mono_ns: int = 0  # when it wrote this record (its main loop's last beat)
    counters: dict[str, int] = field(default_factory=dict)
    rates_hz: dict[str, float] = field(default_factory=dict)
    latency_ms: dict[str, dict[str, float]] = field(default_factory=dict)  # stage -> {"p50", "p99"}
    cpu_percent: float = 0.0  # of one core
    rss_mb: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)  # what a process adds (the supervisor: its process table)
    age_s: float | None = None  # seconds since the beat, set by the reader (never in the ring)


def encode_health(record: HealthRecord) -> bytes:
    return _dump("health record", dataclasses.asdict(record))


def decode_health(payload: bytes | bytearray | memoryview | str) -> HealthRecord:
    top = _load("health record", payload)
    return HealthRecord(
        name=top.text("name"), state=top.text("state", COMPONENT_STATES), reason=top.text("reason"),
        pid=top.integer("pid", optional=True), alive_mono_ns=top.integer("alive_mono_ns"),
        counters=top.number_map("counters", integers=True), rates_hz=top.number_map("rates_hz"),
        latency_ms=_latency(top.obj("latency_ms")),
        cpu_percent=top.number("cpu_percent"), rss_mb=top.number("rss_mb"),
        extra=dict(top.obj("extra").data), age_s=top.number("age_s", optional=True),
    )


def _latency(stages: _Fields) -> dict[str, dict[str, float]]:
    return {stage: stages.number_map(stage) for stage in stages.data}

"""Per-process health: each process publishes a ``HealthRecord`` (interfaces/health.py) into its
``health-<name>`` ring.

The supervisor reads them to find stuck processes (no beat for longer than the heartbeat
timeout), the publisher turns them into the 1 Hz status message, the bridge and ``usv-edge run``
read them too. A record is only refreshed by the process's own main loop (``beat``), never by a
helper thread, so a stuck loop shows as a stale record.

Record: name, pid, state (starting|ok|degraded|failed), reason, alive_mono_ns, counters,
rates_hz, latency_ms ({stage: {p50, p99}}), cpu_percent, rss_mb, and an ``extra`` table a process
may fill (the supervisor puts its process table there). ``read_health`` decodes each strictly (a
malformed record is refused with the field named, and logged) and adds ``age_s`` (seconds since
the last beat); readers get the ``HealthRecord`` itself.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections import deque
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from edge_runtime.config import SupervisorConfig
from edge_runtime.interfaces.health import HealthRecord, decode_health, encode_health
from edge_runtime.interfaces.messages import MessageError
from edge_runtime.runtime.shm import LatestRing, RingReader
from edge_runtime.runtime.streams import HEALTH, HEALTH_SLOT_BYTES, health_ring
from edge_runtime.runtime.logs import RateLimitedLog
from edge_runtime.runtime.stamps import Stamp

STATES = ("starting", "ok", "degraded", "failed")
PUBLISH_PERIOD_S = 0.25
RATE_WINDOW_S = 2.0
LATENCY_WINDOW = 256  # samples per stage behind p50/p99
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
PAGE_SIZE = os.sysconf("SC_PAGE_SIZE")

log = logging.getLogger(__name__)
_bad_records = RateLimitedLog(log)  # a process writing malformed records would say so at every read


def proc_cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a process from /proc/<pid>/stat (None if it is gone)."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text(errors="replace")
    except OSError:
        return None
    fields = text[text.rfind(")") + 2 :].split()  # the command name may hold spaces and ')'
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def proc_rss_mb(pid: int) -> float | None:
    """Resident set size in MB from /proc/<pid>/statm (None if the process is gone)."""
    try:
        return int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * PAGE_SIZE / 1e6
    except (OSError, IndexError, ValueError):
        return None


class CpuMeter:
    """CPU use of one process in percent of one core, averaged over spans of at least ``span_s``
    (shorter spans are a handful of clock ticks: too coarse to mean anything)."""

    def __init__(self, pid: int, span_s: float = 1.0) -> None:
        self.pid = pid
        self.span_s = span_s
        self._last = (time.monotonic(), proc_cpu_seconds(pid) or 0.0)
        self._percent: float | None = None

    def percent(self) -> float | None:
        """The latest average (None until one span has passed, or once the process is gone)."""
        now = time.monotonic()
        then, before = self._last
        if now - then >= self.span_s:
            cpu = proc_cpu_seconds(self.pid)
            if cpu is None:
                return None
            self._last = (now, cpu)
            self._percent = 100.0 * (cpu - before) / (now - then)
        return self._percent


def _rate(events: deque[int], now_ns: int) -> float:
    """Events per second: from the spacing of the window's events while they keep coming (no
    quantisation to 1/window), decaying as counts over the window once they stop."""
    if len(events) < 2:
        return len(events) / RATE_WINDOW_S
    interval = (events[-1] - events[0]) / (len(events) - 1)
    if interval > 0 and now_ns - events[-1] <= 2 * interval:
        return 1e9 / interval
    return len(events) / RATE_WINDOW_S


class HealthReporter:
    """What one process says about itself; call ``beat()`` from its main loop, as often as you like."""

    def __init__(self, instance: str, name: str, *, period_s: float = PUBLISH_PERIOD_S) -> None:
        self.name = name
        self.state = "starting"
        self.reason = ""
        self.counters: dict[str, int] = {}
        self.extra: dict[str, Any] = {}
        self._period_ns = int(period_s * 1e9)
        self._events: dict[str, deque[int]] = {}
        self._latency: dict[str, deque[float]] = {}
        self._cpu = CpuMeter(os.getpid())
        self._seq = 0
        self._last_publish_ns = 0
        self._reason_log = RateLimitedLog(log)  # a reason that changes while the state stays: one line per window
        self._ring = LatestRing(health_ring(instance, name), HEALTH_SLOT_BYTES, HEALTH.slots, create=True)
        self._seq = self._ring.last_seq + 1
        self.publish()

    def set_state(self, state: str, reason: str = "") -> None:
        """``ok`` / ``degraded`` / ``failed`` with a reason a person can act on; published at once."""
        if state not in STATES:
            raise ValueError(f"health state must be one of {STATES}, got {state!r}")
        changed = (state, reason) != (self.state, self.reason)
        new_state = state != self.state
        self.state, self.reason = state, reason
        if changed:
            if state in ("degraded", "failed"):
                if new_state:
                    log.warning("%s: %s: %s", self.name, state, reason or "(no reason given)")
                else:
                    self._reason_log.warning("%s: still %s: %s", self.name, state, reason, key=state)
            self.publish()

    def count(self, counter: str, n: int = 1) -> None:
        self.counters[counter] = self.counters.get(counter, 0) + n

    def tick(self, rate: str) -> None:
        """One event of a stream whose rate (Hz over the last two seconds) is reported."""
        now = time.monotonic_ns()
        events = self._events.setdefault(rate, deque())
        events.append(now)
        while events and now - events[0] > RATE_WINDOW_S * 1e9:
            events.popleft()

    def latency(self, stage: str, ms: float) -> None:
        self._latency.setdefault(stage, deque(maxlen=LATENCY_WINDOW)).append(float(ms))

    def beat(self) -> None:
        """Publish if the last record is older than the period (cheap to call every loop)."""
        if time.monotonic_ns() - self._last_publish_ns >= self._period_ns:
            self.publish()

    def _rates(self, now_ns: int) -> dict[str, float]:
        rates = {}
        for rate, events in self._events.items():
            while events and now_ns - events[0] > RATE_WINDOW_S * 1e9:
                events.popleft()
            rates[rate] = round(_rate(events, now_ns), 2)
        return rates

    def snapshot(self) -> HealthRecord:
        now_ns = time.monotonic_ns()
        return HealthRecord(
            name=self.name,
            pid=os.getpid(),
            state=self.state,
            reason=self.reason,
            alive_mono_ns=now_ns,
            counters=dict(self.counters),
            rates_hz=self._rates(now_ns),
            latency_ms={
                stage: {"p50": round(float(np.percentile(values, 50)), 3),
                        "p99": round(float(np.percentile(values, 99)), 3)}
                for stage, values in self._latency.items() if values
            },
            cpu_percent=round(self._cpu.percent() or 0.0, 1),
            rss_mb=round(proc_rss_mb(os.getpid()) or 0.0, 1),
            extra=self.extra,
        )

    def publish(self) -> None:
        record = self.snapshot()
        try:
            payload = encode_health(record)
            problem = f"extra health data of {len(payload)} bytes left out" if len(payload) > HEALTH_SLOT_BYTES else ""
        except MessageError as error:  # a NaN a process put in "extra"
            payload, problem = b"", f"extra health data left out: {error}"
        if problem:  # an overgrown or unencodable "extra" must not cost the heartbeat
            record = dataclasses.replace(record, extra={"error": problem})
            payload = encode_health(record)
        self._ring.write(payload, Stamp.now(self._seq))
        self._seq += 1
        self._last_publish_ns = record.alive_mono_ns

    def close(self) -> None:
        self._ring.close()


def silence_limit_s(record: HealthRecord, timeouts: SupervisorConfig) -> float:
    """How long a process may go without a health record: the startup timeout while it still says
    ``starting`` (loading a model, compiling it for OpenVINO, takes seconds), the heartbeat timeout after."""
    return timeouts.startup_timeout_s if record.state == "starting" else timeouts.heartbeat_timeout_s


def read_health(instance: str, names: Iterable[str],
                timeouts: SupervisorConfig | None = None) -> dict[str, HealthRecord | None]:
    """Each process's latest health record, with ``age_s`` set (None: it never published, its ring
    is unreadable, or its record was refused).

    With ``timeouts``, a record older than its ``silence_limit_s`` is reported with state ``failed``
    and a reason saying how long the process has been silent (it is dead or stuck).
    """
    result: dict[str, HealthRecord | None] = {}
    now_ns = time.monotonic_ns()
    for name in names:
        with RingReader(health_ring(instance, name)) as reader:
            ring = reader.ring()
            latest = ring.latest() if ring is not None else None
        health = _decode(name, latest.payload) if latest is not None else None
        if health is not None:
            health = dataclasses.replace(health, age_s=round((now_ns - health.alive_mono_ns) / 1e9, 3))
            if timeouts is not None and health.age_s > silence_limit_s(health, timeouts):
                reason = (f"no heartbeat for {health.age_s:.1f} s (last state {health.state}"
                          + (f": {health.reason}" if health.reason else "") + ")")
                health = dataclasses.replace(health, state="failed", reason=reason)
        result[name] = health
    return result


def process_table(supervisor: HealthRecord | None) -> dict[str, dict]:
    """The supervisor's process table from its health record (empty when there is no record, or
    when its ``extra`` was left out for being too large)."""
    return supervisor.extra.get("processes", {}) if supervisor is not None else {}


def with_process_table(records: dict[str, HealthRecord | None],
                       processes: dict[str, dict]) -> dict[str, HealthRecord | None]:
    """The records corrected by what the supervisor knows (its ``processes()`` table): a process it
    saw die is ``failed`` from that moment (its last record, written while it was alive, says
    nothing about now), and a record left by an earlier pid of a restarted process is not the new
    process's word (``starting`` until the new pid reports)."""
    corrected = dict(records)
    for name, process in processes.items():
        if name not in corrected:
            continue
        record = corrected[name]
        if not process.get("running"):
            why = process.get("last_exit") or "not running"
            reason = f"down ({why}); {process.get('restarts', 0)} restarts so far"
            corrected[name] = dataclasses.replace(record or HealthRecord(name, "failed"), name=name, state="failed",
                                                  pid=None, rates_hz={}, reason=reason)
        elif record is not None and process.get("pid") is not None and record.pid != process["pid"]:
            corrected[name] = dataclasses.replace(
                record, state="starting", pid=process["pid"],
                reason=f"restarted as pid {process['pid']}, no health record from it yet")
    return corrected


def _decode(name: str, payload: bytes) -> HealthRecord | None:
    try:
        return decode_health(payload)
    except MessageError as error:
        _bad_records.warning("health record of %s refused: %s", name, error, key=name)
        return None

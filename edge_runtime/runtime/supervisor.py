"""The supervisor: one spawned OS process per enabled entry of the process table, restarted with
back-off when it dies or stops beating, all stopped within 5 s on request.

Why this shape: plain stdlib multiprocessing with the ``spawn`` start method (zenoh runs a tokio
runtime that a forked child would inherit dead), SIGTERM then SIGKILL for stragglers, and
liveness from each process's own health ring (a process whose main loop hangs stops beating even
though its pid is alive), as openpilot's manager does. The supervisor publishes its own health
record ("supervisor") whose ``extra["processes"]`` says, per process, whether it runs, how often
it was restarted and why it last died; the publisher turns that into the status message.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.process import BaseProcess

from edge_runtime.config import RuntimeConfig
from edge_runtime.runtime import lifecycle
from edge_runtime.runtime.backoff import Backoff
from edge_runtime.runtime.health import HealthReporter, read_health, silence_limit_s
from edge_runtime.runtime.logs import install_flood_filter
from edge_runtime.runtime.processes import ProcessSpec, enabled_processes, resolve_entry
from edge_runtime.runtime.shm import owned_instance, unlink_dead_instances, unlink_instance
from edge_runtime.systemd import SystemdNotifier

STOP_TIMEOUT_S = 5.0  # the spec: everything gone within 5 s of SIGINT/SIGTERM
KILL_GRACE_S = 0.5  # of those, kept for SIGKILL and reaping
STABLE_AFTER_S = 30.0  # a process that ran this long has its back-off reset
HEALTH_CHECK_S = 0.5
SYSTEMD_CHECK_S = 0.5  # how often (at most) the systemd READY / WATCHDOG decision is taken
OUTPUT = ("publisher", "detections")  # the process and rate whose flow means "perception output published"
SUPERVISOR = "supervisor"
LOG_FORMAT = "%(asctime)s %(processName)s[%(process)d] %(levelname)s %(name)s: %(message)s"

log = logging.getLogger(__name__)


def child_main(entry: str, config: RuntimeConfig, instance: str, name: str, log_level: int) -> None:
    """What a spawned process runs: logging and stop handlers first, then the entry function."""
    logging.basicConfig(level=log_level, format=LOG_FORMAT)
    install_flood_filter()  # a warning repeated per frame shows as a few lines with a count, not a scroll
    lifecycle.install_stop_handlers()
    try:
        resolve_entry(entry)(config, instance, name)
    except Exception:
        logging.getLogger(name).exception("%s crashed", name)
        raise SystemExit(1) from None


def exit_reason(exitcode: int | None) -> str:
    if exitcode is None:
        return "still running"
    if exitcode < 0:
        try:
            return f"killed by signal {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    if exitcode == 0:
        return "exited with code 0 although no stop was requested"
    return f"exited with code {exitcode}"


@dataclass
class Child:
    """What the supervisor knows about one process of the table."""

    spec: ProcessSpec
    backoff: Backoff  # restarts of this process (reset once it ran STABLE_AFTER_S)
    process: BaseProcess | None = None
    started_at: float = 0.0
    restarts: int = 0
    restart_at: float | None = None
    last_reason: str = ""
    beating: bool = False  # a health record of this very pid was seen

    @property
    def running(self) -> bool:
        return self.process is not None and self.process.is_alive()


class Supervisor:
    """Start with ``start()``, call ``poll()`` regularly (or ``run()``), end with ``stop()``."""

    def __init__(self, config: RuntimeConfig, instance: str, specs: Sequence[ProcessSpec] | None = None,
                 *, log_level: int | None = None) -> None:
        self.config = config
        self.instance = instance
        timeouts = config.supervisor
        self.children = {s.name: Child(s, Backoff(timeouts.restart_backoff_s, timeouts.max_backoff_s,
                                                  stable_s=STABLE_AFTER_S))
                         for s in (enabled_processes(config) if specs is None else specs)}
        self.log_level = logging.getLogger().getEffectiveLevel() if log_level is None else log_level
        self._context = multiprocessing.get_context("spawn")
        self._health: HealthReporter | None = None
        self._next_health_check = 0.0
        self._unreaped: list[BaseProcess] = []  # declared failed while SIGKILL had not landed yet
        self.stopping = False

    # --- starting and watching -------------------------------------------------------------

    def start(self) -> None:
        stale = unlink_dead_instances()
        if stale:
            log.info("removed %d shared-memory rings left by runtimes that died: %s", len(stale), ", ".join(stale))
        self._health = HealthReporter(self.instance, SUPERVISOR)
        for child in self.children.values():
            self._spawn(child)
        self._publish()

    def _spawn(self, child: Child) -> None:
        spec = child.spec
        process = self._context.Process(
            target=child_main, name=spec.name, daemon=False,
            args=(spec.entry, self.config, self.instance, spec.name, self.log_level),
        )
        process.start()
        child.process, child.started_at, child.restart_at, child.beating = process, time.monotonic(), None, False
        child.backoff.succeeded(child.started_at)
        log.info("started %s (pid %d, %s)", spec.name, process.pid, spec.entry)

    def poll(self) -> None:
        """Reap the dead, kill the stuck, restart what is due; publish the supervisor's health."""
        if self.stopping:
            return
        now = time.monotonic()
        self._reap()
        for child in self.children.values():
            if child.process is not None and not child.process.is_alive():
                self._failed(child, exit_reason(child.process.exitcode), now)
            elif child.process is None and child.restart_at is not None and now >= child.restart_at:
                child.restarts += 1
                self._spawn(child)
        if now >= self._next_health_check:
            self._next_health_check = now + HEALTH_CHECK_S
            self._check_heartbeats(now)
        self._publish()

    def _check_heartbeats(self, now: float) -> None:
        running = [c for c in self.children.values() if c.running]
        records = read_health(self.instance, [c.spec.name for c in running])
        timeouts = self.config.supervisor
        for child in running:
            record = records[child.spec.name]
            mine = record is not None and record.pid == child.process.pid
            child.beating = child.beating or mine
            if mine and record.age_s > silence_limit_s(record, timeouts):
                reason = f"missed heartbeat: no health record for {record.age_s:.1f} s (state {record.state})"
            elif not child.beating and now - child.started_at > timeouts.startup_timeout_s:
                reason = f"missed heartbeat: none within {timeouts.startup_timeout_s:g} s of start"
            else:
                continue
            child.process.kill()  # a stuck loop may never see SIGTERM
            child.process.join(KILL_GRACE_S)
            self._failed(child, reason, now)

    def _failed(self, child: Child, reason: str, now: float) -> None:
        pid = child.process.pid if child.process is not None else -1
        if child.process is not None:
            child.process.join(0)
            if child.process.is_alive():  # a busy machine: closing it now would raise ValueError
                self._unreaped.append(child.process)
            else:
                child.process.close()
        child.process = None
        delay = child.backoff.failed(now)
        child.restart_at = now + delay
        child.last_reason = reason
        log.error("%s (pid %d) %s; restart %d in %.1f s", child.spec.name, pid, reason, child.restarts + 1, delay)

    def _reap(self) -> None:
        """Close the processes declared failed before SIGKILL had ended them, once it has."""
        for process in [p for p in self._unreaped if not p.is_alive()]:
            process.close()
            self._unreaped.remove(process)

    def processes(self) -> dict[str, dict]:
        """Per process: pid, running, critical, restarts, last exit reason."""
        return {
            name: {
                "pid": c.process.pid if c.process is not None else None,
                "running": c.running,
                "critical": c.spec.critical,
                "restarts": c.restarts,
                "last_exit": c.last_reason,
            }
            for name, c in self.children.items()
        }

    def _publish(self) -> None:
        if self._health is None:
            return
        down = [c for c in self.children.values() if not c.running]
        critical = [c.spec.name for c in down if c.spec.critical]
        if critical:
            self._health.set_state("failed", "down: " + ", ".join(critical))
        elif down:
            self._health.set_state("degraded", "down: " + ", ".join(c.spec.name for c in down))
        else:
            self._health.set_state("ok")
        self._health.counters = {"restarts": sum(c.restarts for c in self.children.values())}
        self._health.extra = {"processes": self.processes()}
        self._health.beat()

    # --- stopping --------------------------------------------------------------------------

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> list[str]:
        """SIGTERM everything, SIGKILL what is left near the deadline, unlink shared memory.
        Returns the names that had to be killed."""
        self.stopping = True
        deadline = time.monotonic() + timeout_s - KILL_GRACE_S
        alive = [c for c in self.children.values() if c.running]
        for child in alive:
            child.process.terminate()
        for child in alive:
            child.process.join(max(0.0, deadline - time.monotonic()))
        killed = [c for c in alive if c.process.is_alive()]
        for child in killed:
            log.warning("%s (pid %d) ignored SIGTERM; killing it", child.spec.name, child.process.pid)
            child.process.kill()
        for child in killed:
            child.process.join(KILL_GRACE_S / 2)
        for process in self._unreaped:
            process.kill()
            process.join(KILL_GRACE_S / 2)
        if self._health is not None:
            self._health.close()
            self._health = None
        removed = unlink_instance(self.instance)
        log.info("stopped %d processes (%d killed); removed %d shared-memory rings",
                 len(alive), len(killed), len(removed))
        return [c.spec.name for c in killed]

    def run(self, duration_s: float | None = None, on_second: Callable[["Supervisor"], None] | None = None,
            poll_s: float = 0.05) -> str:
        """Supervise until SIGINT/SIGTERM (or ``duration_s``), calling ``on_second`` once a second;
        then stop. Returns why it stopped."""
        why: list[str] = []

        def on_signal(signum: int, frame: object) -> None:
            why.append(signal.Signals(signum).name)

        previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        notifier = SystemdNotifier()
        systemd_period = min(SYSTEMD_CHECK_S, (notifier.watchdog_interval_s or SYSTEMD_CHECK_S) / 2)
        next_systemd = 0.0
        try:
            self.start()
            started = time.monotonic()
            next_second = started + 1.0
            while not why:
                self.poll()
                now = time.monotonic()
                if notifier.enabled and now >= next_systemd:
                    next_systemd = now + systemd_period
                    self.notify_systemd(notifier)
                if duration_s is not None and now - started >= duration_s:
                    why.append(f"--duration {duration_s:g} s reached")
                elif on_second is not None and now >= next_second:
                    next_second += 1.0
                    on_second(self)
                time.sleep(poll_s)
        finally:
            notifier.stopping()
            self.stop()
            for signum, handler in previous.items():
                signal.signal(signum, handler)
        return why[0]


    def notify_systemd(self, notifier: SystemdNotifier) -> None:
        """READY=1 once perception output is published; WATCHDOG=1 only while every critical process
        runs, beats and is not failed and that output keeps flowing (so systemd restarts a stuck
        pipeline); STATUS= a one-line summary for `systemctl status`."""
        critical = [c for c in self.children.values() if c.spec.critical]
        names = {c.spec.name for c in critical} | {OUTPUT[0]}
        records = read_health(self.instance, sorted(names), self.config.supervisor)
        output = records[OUTPUT[0]]
        rate_hz = output.rates_hz.get(OUTPUT[1], 0) if output is not None else 0
        producing = rate_hz > 0
        problems = [c.spec.name for c in critical
                    if not (c.running and c.beating and (record := records[c.spec.name]) is not None
                            and record.state != "failed")]
        if producing:
            notifier.ready()
        notifier.watchdog(producing and not problems)
        notifier.status(f"{OUTPUT[1]} {rate_hz:g} Hz"
                        + (f"; not ok: {', '.join(problems)}" if problems else "")
                        + ("" if producing else "; no perception output"))


def default_instance(config: RuntimeConfig) -> str:
    """A per-run instance name: two runtimes on one host never share rings, and the rings of one
    that died are recognised by the next (``owned_instance``)."""
    return owned_instance(config.vessel.name.replace("-", "_"), os.getpid())

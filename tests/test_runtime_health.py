"""Health records: what a process publishes is what others read; a silent process reads as failed."""

from __future__ import annotations

import multiprocessing
import os
import time
import uuid
from collections.abc import Iterator

import pytest

from edge_runtime.config import SupervisorConfig
from edge_runtime.interfaces.health import HealthRecord
from edge_runtime.runtime.health import HealthReporter, read_health
from edge_runtime.runtime.shm import unlink_instance


@pytest.fixture
def instance() -> Iterator[str]:
    name = f"test_{uuid.uuid4().hex[:10]}"
    yield name
    unlink_instance(name)


def busy_reporter(instance: str, seconds: float) -> None:
    reporter = HealthReporter(instance, "worker")
    reporter.set_state("ok")
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        sum(range(10_000))  # burn CPU so cpu_percent has something to show
        reporter.tick("frames")
        reporter.count("frames")
        reporter.beat()
        time.sleep(0.01)
    reporter.publish()


def timeouts(heartbeat_s: float, startup_s: float = 60.0) -> SupervisorConfig:
    return SupervisorConfig(restart_backoff_s=1.0, max_backoff_s=5.0, heartbeat_timeout_s=heartbeat_s, startup_timeout_s=startup_s)


def test_another_process_reads_the_record_then_sees_it_go_stale(instance: str) -> None:
    assert read_health(instance, ["worker"]) == {"worker": None}
    child = multiprocessing.get_context("spawn").Process(target=busy_reporter, args=(instance, 1.5))
    child.start()
    child.join(60)
    assert child.exitcode == 0
    health = read_health(instance, ["worker"], timeouts(heartbeat_s=30))["worker"]
    assert isinstance(health, HealthRecord) and health.pid == child.pid and health.state == "ok"
    assert 20 < health.counters["frames"] < 160
    assert 10 < health.rates_hz["frames"] < 110
    assert health.cpu_percent > 0 and health.rss_mb > 10
    time.sleep(0.3)
    stale = read_health(instance, ["worker"], timeouts(heartbeat_s=0.2))["worker"]
    assert stale.state == "failed" and stale.age_s > 0.2
    assert stale.reason.startswith("no heartbeat for") and "last state ok" in stale.reason


def test_a_starting_record_goes_stale_only_after_the_startup_timeout(instance: str) -> None:
    reporter = HealthReporter(instance, "perception")  # "starting" until its model is loaded
    time.sleep(0.3)
    starting = read_health(instance, ["perception"], timeouts(heartbeat_s=0.2, startup_s=30))["perception"]
    assert starting.state == "starting" and starting.age_s > 0.2
    late = read_health(instance, ["perception"], timeouts(heartbeat_s=0.2, startup_s=0.25))["perception"]
    assert late.state == "failed" and "last state starting" in late.reason
    reporter.set_state("ok")
    time.sleep(0.3)
    assert read_health(instance, ["perception"], timeouts(heartbeat_s=0.2, startup_s=30))["perception"].state == "failed"
    reporter.close()


def test_latency_percentiles_states_and_period(instance: str) -> None:
    reporter = HealthReporter(instance, "perception", period_s=10.0)
    assert read_health(instance, ["perception"])["perception"].state == "starting"  # published at creation
    for ms in range(1, 101):
        reporter.latency("inference", float(ms))
    reporter.beat()  # within the period: nothing new published
    assert read_health(instance, ["perception"])["perception"].latency_ms == {}
    reporter.set_state("degraded", "radar_lost")  # a state change is published at once
    health = read_health(instance, ["perception"])["perception"]
    assert (health.state, health.reason, health.pid) == ("degraded", "radar_lost", os.getpid())
    assert health.latency_ms["inference"]["p50"] == pytest.approx(50.5)
    assert health.latency_ms["inference"]["p99"] == pytest.approx(99.01)
    with pytest.raises(ValueError, match="health state must be one of"):
        reporter.set_state("fine")
    reporter.close()

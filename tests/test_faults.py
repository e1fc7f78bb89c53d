"""The fault-injection suite: one test per fault, each with the observable it checks (health and
status, counters, back-off, bounded log lines, no crash). Real OS processes, real zenoh sessions on
127.0.0.1 with multicast scouting off, real files; each test takes seconds. docs/reliability.md
lists the faults, what the runtime does and which test here shows it."""

from __future__ import annotations

import dataclasses
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import (free_port, new_instance, running_publisher, runtime_config, specs, subscriber_session,
                     wait_until)
from test_drivers_replay import SPEED, dataset, replay_config  # noqa: F401 - dataset is a fixture

from edge_runtime.interfaces.health import HealthRecord
from edge_runtime.interfaces.messages import decode_info, decode_status
from edge_runtime.run import status_line
from edge_runtime.runtime.health import HealthReporter, read_health
from edge_runtime.runtime.lifecycle import stop_requested, wait_for_stop
from edge_runtime.runtime.processes import ProcessSpec
from edge_runtime.runtime.shm import SHM_DIR, LatestRing, owned_instance, ring_name, unlink_instance
from edge_runtime.runtime.supervisor import Supervisor

NO_MODEL = Path("/nonexistent/model.onnx")  # the publisher's info reply says so; nothing here needs a model


def always(config: object) -> bool:
    return True


def beats(config: object, instance: str, name: str) -> None:
    """A process that is fine: says ok and beats until asked to stop."""
    health = HealthReporter(instance, name)
    health.set_state("ok")
    while not stop_requested():
        health.beat()
        wait_for_stop(0.05)
    health.close()


PERCEPTION = ProcessSpec("perception", f"{__name__}:beats", True, always)
SENSORS = ProcessSpec("sensors", "edge_runtime.drivers.process:main", True, always)


def test_a_dead_critical_process_fails_health_at_once_not_after_its_heartbeat_timeout() -> None:
    """Killed, a critical process's last record still says "ok" for the whole heartbeat timeout
    (30 s here); the supervisor knows it is dead within a poll, and so must the status message
    and `usv-edge run`'s line. The restart is held back (back-off 20 s) to keep it dead meanwhile."""
    port, instance = free_port(), new_instance()
    config = runtime_config(NO_MODEL, port, outputs={"status_hz": 4.0},
                            supervisor={"heartbeat_timeout_s": 30.0, "restart_backoff_s": 20.0,
                                        "max_backoff_s": 20.0})
    supervisor = Supervisor(config, instance, [PERCEPTION, *specs("publisher")])
    supervisor.start()
    try:
        with subscriber_session(port) as session:
            statuses = session.declare_subscriber(f"{config.zenoh.prefix}/status")

            def latest_status():
                supervisor.poll()
                got = None
                while (sample := statuses.try_recv()) is not None:
                    got = decode_status(sample.payload.to_bytes())
                return got

            before = wait_until(lambda: (s := latest_status()) and s.components["perception"].state == "ok" and s,
                                90, "a status with perception ok")
            assert before.health != "failed"
            os.kill(supervisor.processes()["perception"]["pid"], signal.SIGKILL)
            wait_until(lambda: (supervisor.poll(), not supervisor.processes()["perception"]["running"])[1], 10,
                       "the supervisor to see perception dead")
            line = status_line(supervisor, 1)
            assert " | failed (perception: down (killed by signal SIGKILL)" in line, line
            after = wait_until(lambda: (s := latest_status()) and s.health == "failed" and s, 10,
                               "a status saying failed")
            assert after.components["perception"].state == "failed"
            assert any("perception: failed (down (killed by signal SIGKILL)" in r for r in after.degraded), after.degraded
    finally:
        supervisor.stop()


def watch_sensors(supervisor: Supervisor, until, timeout_s: float, what: str) -> list[HealthRecord]:
    """Poll the supervisor and collect every distinct health record of the driver until ``until(records)``."""
    records: list[HealthRecord] = []

    def seen() -> bool:
        supervisor.poll()
        record = read_health(supervisor.instance, ["sensors"])["sensors"]
        if record is not None and (not records or record.alive_mono_ns != records[-1].alive_mono_ns):
            records.append(record)
        return bool(until(records))

    wait_until(seen, timeout_s, what, step_s=0.02)
    return records


def replay_copy(dataset: Path, tmp_path: Path) -> Path:
    root = tmp_path / "ws"
    shutil.copytree(dataset, root)
    first = sorted((root / "image").iterdir())[0]
    first.write_bytes(b"\xff\xd8 not a jpeg")  # counted as bad_images once per pass
    return root


def test_a_replay_folder_that_disappears_backs_off_degraded_without_a_log_flood(
        dataset: Path, tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    root = replay_copy(dataset, tmp_path)
    config = replay_config(root, speed=SPEED, loop=True)
    supervisor = Supervisor(config, new_instance(), [SENSORS])
    supervisor.start()
    try:
        watch_sensors(supervisor, lambda r: r and r[-1].counters.get("camera_frames", 0) >= 3, 60, "frames")
        capfd.readouterr()
        shutil.rmtree(root)
        records = watch_sensors(supervisor, lambda r: r[-1].counters.get("reconnects", 0) >= 3, 20,
                                "three reopen attempts")
        log = capfd.readouterr().err
        # (while rmtree is still at work the folder is there but none of its frames is readable)
        lost = ("the folder disappeared while it played", "frames is readable")
        assert any(why in r.reason for r in records for why in lost), [r.reason for r in records]
        assert "no such folder" in records[-1].reason  # then each reopen says why it failed
        assert {r.state for r in records[1:]} == {"degraded"}, [(r.state, r.reason) for r in records]
        assert supervisor.processes()["sensors"]["restarts"] == 0  # it backed off instead of getting stuck
        assert log.count("\n") < 40, log[-3000:]  # thousands a second before
    finally:
        supervisor.stop()


def test_driver_back_off_resets_after_a_good_period_and_counters_add_up_over_reopens(
        dataset: Path, tmp_path: Path) -> None:
    root = replay_copy(dataset, tmp_path)
    away = root.with_name("ws-away")
    config = replay_config(root, speed=SPEED, loop=True)
    config = dataclasses.replace(config, supervisor=dataclasses.replace(
        config.supervisor, restart_backoff_s=0.3, max_backoff_s=1.2))
    supervisor = Supervisor(config, new_instance(), [SENSORS])
    supervisor.start()
    try:
        counted = lambda r: r and r[-1].counters.get("bad_images", 0) >= 2
        before = watch_sensors(supervisor, counted, 60, "two passes over the bad image")[-1].counters
        root.rename(away)  # lost until the back-off reached its cap
        watch_sensors(supervisor, lambda r: "reopening in 1.2 s" in r[-1].reason, 20, "the back-off at its cap")
        away.rename(root)
        back = watch_sensors(supervisor, lambda r: r[-1].state == "ok", 20, "data again")[-1].counters
        assert back["bad_images"] >= before["bad_images"]  # totals, not the new source's own count
        time.sleep(1.5)  # longer than the longest wait: a good period
        root.rename(away)
        lost = watch_sensors(supervisor, lambda r: "reopening" in r[-1].reason, 20, "the next loss")[-1]
        assert "reopening in 0.3 s" in lost.reason, lost.reason  # not the 1.2 s of before
        assert lost.counters["bad_images"] >= back["bad_images"] and lost.counters["reconnects"] >= 3
    finally:
        supervisor.stop()


def test_a_querier_gets_the_info_reply_and_does_not_wait_for_its_timeout() -> None:
    """The queryable ends every query after replying; a query left open makes the querier wait
    for its whole timeout (20 s here) although the reply came at once."""
    with running_publisher(NO_MODEL) as (pub, _), subscriber_session(pub.port) as session:
        wait_until(lambda: list(session.liveliness().get(f"{pub.prefix}/alive", timeout=2.0)), 90, "the publisher")
        started = time.monotonic()
        replies = list(session.get(f"{pub.prefix}/info", timeout=20.0))
        elapsed = time.monotonic() - started
        assert len(replies) == 1 and replies[0].ok is not None
        assert decode_info(replies[0].ok.payload.to_bytes()).vessel == "test-vessel"
        assert elapsed < 10.0, f"the query stayed open: {elapsed:.1f} s"


KILLED_RUNTIME = """
import os, sys, time
sys.path.insert(0, {tests!r})
from test_faults import PERCEPTION
from edge_runtime.config import config_from_toml
from edge_runtime.runtime.shm import owned_instance
from edge_runtime.runtime.shm import SHM_DIR, LatestRing, owned_instance, ring_name, unlink_instance
from edge_runtime.runtime.supervisor import Supervisor
supervisor = Supervisor(config_from_toml(""), owned_instance("fault", os.getpid()), [PERCEPTION])
supervisor.start()
print(supervisor.instance, flush=True)
while True:
    supervisor.poll()
    time.sleep(0.05)
"""


def test_rings_of_a_supervisor_killed_by_sigkill_are_removed_by_the_next_start() -> None:
    runtime = subprocess.Popen([sys.executable, "-c", KILLED_RUNTIME.format(tests=str(Path(__file__).parent))],
                               stdout=subprocess.PIPE, text=True)
    live = LatestRing(ring_name(owned_instance("live", os.getpid()), "camera"), 64, 2, create=True)
    try:
        dead_instance = runtime.stdout.readline().strip()
        wait_until(lambda: read_health(dead_instance, ["perception"])["perception"], 60, "the perception ring")
        runtime.kill()
        runtime.wait(10)
        left = sorted(SHM_DIR.glob(f"usv-{dead_instance}-*"))
        assert {p.name.rsplit("-", 1)[-1] for p in left} >= {"supervisor", "perception"}
        supervisor = Supervisor(runtime_config(NO_MODEL, free_port()), new_instance(), [])
        supervisor.start()
        supervisor.stop()
        assert not any(p.exists() for p in left)
        assert live.path.exists()  # a live runtime's rings are left alone
    finally:
        if runtime.poll() is None:
            runtime.kill()
        live.close()
        unlink_instance(owned_instance("live", os.getpid()))


def test_a_bad_file_in_every_frame_is_counted_but_logged_once_per_window(
        dataset: Path, tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "ws"
    shutil.copytree(dataset, root)
    for csv in (root / "radar").iterdir():
        csv.write_bytes(b"\xff\xfe not utf-8")
    supervisor = Supervisor(replay_config(root, speed=SPEED, loop=True), new_instance(), [SENSORS])
    supervisor.start()
    try:
        records = watch_sensors(supervisor, lambda r: r and r[-1].counters.get("bad_radar", 0) >= 20, 60,
                                "twenty bad radar files")
        assert records[-1].counters["camera_frames"] >= 15  # the images still play
        lines = [line for line in capfd.readouterr().err.splitlines() if "replay: skipped" in line]
        assert 1 <= len(lines) <= 2, lines  # one per 10 s window, the rest counted into the next
    finally:
        supervisor.stop()

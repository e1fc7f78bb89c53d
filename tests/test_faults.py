"""The fault-injection suite: one test per fault, each with the observable it checks (health and
status, counters, back-off, bounded log lines, no crash). Real OS processes, real zenoh sessions on
127.0.0.1 with multicast scouting off, real files; each test takes seconds. docs/reliability.md
lists the faults, what the runtime does and which test here shows it."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

from helpers import free_port, new_instance, runtime_config, specs, subscriber_session, wait_until

from edge_runtime.interfaces.messages import decode_status
from edge_runtime.run import status_line
from edge_runtime.runtime.health import HealthReporter
from edge_runtime.runtime.lifecycle import stop_requested, wait_for_stop
from edge_runtime.runtime.processes import ProcessSpec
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

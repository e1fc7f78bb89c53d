"""The supervisor's sd_notify calls, received on a real datagram socket while it runs a real
spawned process: READY once output flows, WATCHDOG only while it flows, STOPPING at the end."""

from __future__ import annotations

import os
import socket
import threading
import time
import uuid
from pathlib import Path

import pytest

from edge_runtime.config import load_config
from edge_runtime.runtime.health import HealthReporter
from edge_runtime.runtime.lifecycle import stop_requested
from edge_runtime.runtime.processes import ProcessSpec
from edge_runtime.runtime.supervisor import Supervisor

PRODUCE_S = 2.0
pytestmark = pytest.mark.timeout(120)


def fake_publisher(config, instance: str, name: str) -> None:
    """Publishes "detections" for PRODUCE_S seconds, then keeps beating with nothing flowing: alive
    but stuck, the case only the watchdog catches."""
    health = HealthReporter(instance, name)
    health.set_state("ok")
    started = time.monotonic()
    while not stop_requested():
        if time.monotonic() - started < PRODUCE_S:
            health.tick("detections")
        health.beat()
        time.sleep(0.05)
    health.close()


def test_ready_watchdog_and_stopping(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = str(tmp_path / "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(0.2)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    received: list[tuple[float, str]] = []
    done = threading.Event()

    def listen() -> None:
        while not done.is_set():
            try:
                received.append((time.monotonic(), sock.recv(4096).decode()))
            except socket.timeout:
                pass

    listener = threading.Thread(target=listen)
    listener.start()
    spec = ProcessSpec("publisher", f"{__name__}:fake_publisher", True, lambda c: True)
    supervisor = Supervisor(load_config(None), f"sd_{uuid.uuid4().hex[:8]}", [spec])
    try:
        supervisor.run(duration_s=PRODUCE_S + 6.0)
    finally:
        done.set()
        listener.join()
        sock.close()

    states = [text for _, text in received]
    ready = [t for t, text in received if text.startswith("READY=1")]
    pings = [t for t, text in received if text == "WATCHDOG=1"]
    assert len(ready) == 1 and states[-1] == "STOPPING=1"
    assert pings and pings[0] >= ready[0], "no ping before the pipeline is ready"
    gaps = [b - a for a, b in zip(pings, pings[1:])]
    assert gaps and max(gaps) < 1.0, "pings at half the watchdog interval while output flows"
    # once output stopped (plus the 2 s the rate spans) the pings stop: systemd would restart us
    assert received[-1][0] - pings[-1] >= 2.0, f"pinged until {received[-1][0] - pings[-1]:.1f} s before the end"
    assert any("no perception output" in text for text in states if text.startswith("STATUS="))

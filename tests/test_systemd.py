"""sd_notify datagrams received on real Unix datagram sockets, path and abstract namespace."""

from __future__ import annotations

import logging
import os
import socket
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from edge_runtime.systemd import SystemdNotifier, notify, watchdog_interval_s


@pytest.fixture(params=["path", "abstract"])
def notify_socket(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[str, socket.socket]]:
    """A listening datagram socket like systemd's, and the NOTIFY_SOCKET value naming it."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if request.param == "path":
        name = str(tmp_path / "notify")
        sock.bind(name)
    else:
        name = f"@usv-edge-test-{uuid.uuid4().hex}"
        sock.bind(b"\0" + name[1:].encode())
    sock.settimeout(2.0)
    yield name, sock
    sock.close()


def received(sock: socket.socket) -> list[str]:
    """Every datagram waiting on the socket."""
    messages = []
    sock.settimeout(0.2)
    try:
        while True:
            messages.append(sock.recv(4096).decode())
    except socket.timeout:
        return messages


def test_notify_sends_one_datagram(notify_socket: tuple[str, socket.socket]) -> None:
    name, sock = notify_socket
    assert notify("READY=1", {"NOTIFY_SOCKET": name})
    assert sock.recv(4096) == b"READY=1"


def test_without_notify_socket_everything_is_a_no_op() -> None:
    assert notify("READY=1", {}) is False
    notifier = SystemdNotifier({})
    assert not notifier.enabled and notifier.watchdog_interval_s is None
    notifier.ready()
    notifier.status("x")
    notifier.stopping()
    assert notifier.watchdog(True) is False


def test_a_missing_socket_is_logged_not_raised(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="edge_runtime.systemd"):
        assert notify("READY=1", {"NOTIFY_SOCKET": str(tmp_path / "gone")}) is False
    assert "gone" in caplog.text and "READY=1" in caplog.text


def test_the_supervisor_sequence(notify_socket: tuple[str, socket.socket]) -> None:
    name, sock = notify_socket
    env = {"NOTIFY_SOCKET": name, "WATCHDOG_USEC": "200000", "WATCHDOG_PID": str(os.getpid())}
    notifier = SystemdNotifier(env)
    assert notifier.watchdog_interval_s == pytest.approx(0.1)
    notifier.ready("first detections\npublished")
    notifier.ready()  # only once
    assert notifier.watchdog(True)
    assert not notifier.watchdog(True)  # rate-limited to the interval
    assert not notifier.watchdog(False)  # unhealthy: withheld, so systemd restarts us
    time.sleep(0.12)
    assert not notifier.watchdog(False)
    assert notifier.watchdog(True)
    notifier.status("degraded: radar_lost")
    notifier.status("degraded:  radar_lost")  # the same line: not sent again
    notifier.stopping()
    assert received(sock) == [
        "READY=1\nSTATUS=first detections published", "WATCHDOG=1", "WATCHDOG=1",
        "STATUS=degraded: radar_lost", "STOPPING=1",
    ]


@pytest.mark.parametrize(
    "env,expected",
    [
        ({"WATCHDOG_USEC": "10000000"}, 5.0),
        ({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": "1"}, None),  # for another process
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "ten"}, None),
        ({}, None),
    ],
)
def test_watchdog_interval_is_half_the_timeout_for_this_process(env: dict, expected: float | None) -> None:
    assert watchdog_interval_s(env) == expected

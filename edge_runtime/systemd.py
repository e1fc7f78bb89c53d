"""sd_notify without a library: one datagram per state change to the socket systemd names in
``$NOTIFY_SOCKET`` (READY=1, WATCHDOG=1, STATUS=..., STOPPING=1).

Outside systemd (``NOTIFY_SOCKET`` unset) every call is a no-op, so the runtime behaves the same from
a terminal. A failed send is logged, never raised: a notification must not take the runtime down.
The unit (systemd/usv-edge.service) is ``Type=notify`` with ``WatchdogSec=``; the supervisor says READY
once the first perception output is published and pings the watchdog only while every critical
process is alive and producing, so a stuck pipeline gets restarted by systemd.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Mapping

log = logging.getLogger(__name__)


def _socket_address(path: str) -> str | bytes:
    """'@name' is Linux's abstract namespace (a leading NUL byte); anything else a file path."""
    return b"\0" + path[1:].encode() if path.startswith("@") else path


def notify(state: str, environ: Mapping[str, str] | None = None) -> bool:
    """Send one notification (e.g. "READY=1"); True if a datagram went out."""
    path = (os.environ if environ is None else environ).get("NOTIFY_SOCKET", "")
    if not path:
        return False
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
            sock.sendto(state.encode(), _socket_address(path))
    except OSError as error:
        log.warning("sd_notify %r to NOTIFY_SOCKET=%s failed: %s", state.split("\n")[0], path, error)
        return False
    return True


def watchdog_interval_s(environ: Mapping[str, str] | None = None) -> float | None:
    """How often to send WATCHDOG=1 (half of ``WatchdogSec``, as sd_watchdog_enabled advises), or None
    when systemd runs no watchdog for this process."""
    env = os.environ if environ is None else environ
    usec, pid = env.get("WATCHDOG_USEC", ""), env.get("WATCHDOG_PID", "")
    if pid and pid != str(os.getpid()):
        return None  # meant for another process (e.g. inherited by a child)
    try:
        timeout_s = int(usec) / 1e6
    except ValueError:
        if usec:
            log.warning("ignoring WATCHDOG_USEC=%r: not an integer number of microseconds", usec)
        return None
    return timeout_s / 2.0 if timeout_s > 0 else None


class SystemdNotifier:
    """The supervisor's side of the protocol: ready once, watchdog pings gated on health, stopping."""

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        self._environ = dict(os.environ if environ is None else environ)
        self.watchdog_interval_s = watchdog_interval_s(self._environ)
        self._ready = False
        self._last_ping = float("-inf")
        self._withholding = False
        self._status = ""

    @property
    def enabled(self) -> bool:
        return bool(self._environ.get("NOTIFY_SOCKET"))

    def ready(self, status: str = "perception output published") -> None:
        """READY=1, once (a failed send is retried on the next call): systemd considers the unit
        started (Type=notify)."""
        if not self._ready and self.enabled:
            self._ready = notify(f"READY=1\nSTATUS={_one_line(status)}", self._environ)

    def watchdog(self, healthy: bool) -> bool:
        """Call often; pings at the watchdog interval while ``healthy``, withholds the ping otherwise
        (systemd then kills and restarts the unit after WatchdogSec). True if a ping went out."""
        if self.watchdog_interval_s is None:
            return False
        if not healthy:
            if not self._withholding:
                log.warning("withholding WATCHDOG=1: a critical process is not alive and producing")
            self._withholding = True
            return False
        if self._withholding:
            log.info("critical processes healthy again: WATCHDOG=1 resumes")
            self._withholding = False
        now = time.monotonic()
        if now - self._last_ping < self.watchdog_interval_s:
            return False
        sent = notify("WATCHDOG=1", self._environ)
        if sent:
            self._last_ping = now
        return sent

    def status(self, text: str) -> None:
        """STATUS=..., the line `systemctl status usv-edge` shows; sent only when it changes."""
        line = _one_line(text)
        if line != self._status and notify(f"STATUS={line}", self._environ):
            self._status = line

    def stopping(self) -> None:
        notify("STOPPING=1", self._environ)


def _one_line(text: str) -> str:
    return " ".join(text.split())

"""How a runtime process learns it must stop: SIGTERM from the supervisor, or its parent's death.

Every process entry ``main(config, instance, name)`` loops ``while not stop_requested()`` (or
sleeps with ``wait_for_stop``) and returns promptly once asked. The supervisor calls
``install_stop_handlers`` in each child before the entry runs; SIGINT is ignored there because
Ctrl-C reaches the whole process group and the supervisor alone decides the order of the stop.
A process whose supervisor died (even by SIGKILL) sees its parent pid change and stops too, so
no orphan keeps a camera or a serial port open.
"""

from __future__ import annotations

import os
import signal
import threading
from types import FrameType

_stop = threading.Event()
_parent_pid: int | None = None
PARENT_CHECK_S = 0.2


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    _stop.set()


def install_stop_handlers() -> None:
    """In a supervised child: SIGTERM requests the stop, SIGINT is left to the supervisor."""
    global _parent_pid
    _parent_pid = os.getppid()
    signal.signal(signal.SIGTERM, _on_sigterm)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def request_stop() -> None:
    """Ask this process's loops to stop (for a thread of the process itself, or a test)."""
    _stop.set()


def stop_requested() -> bool:
    if not _stop.is_set() and _parent_pid is not None and os.getppid() != _parent_pid:
        _stop.set()  # the supervisor is gone: nobody would ever stop us
    return _stop.is_set()


def wait_for_stop(timeout_s: float) -> bool:
    """Sleep up to ``timeout_s``, waking at once on a stop request; True when stopping."""
    remaining = timeout_s
    while remaining > 0 and not stop_requested():
        step = min(remaining, PARENT_CHECK_S)
        _stop.wait(step)
        remaining -= step
    return stop_requested()

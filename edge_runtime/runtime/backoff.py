"""The one back-off policy of the runtime: how long to wait before reopening a device, a link or
restarting a process after it failed.

Exponential from ``initial_s`` up to ``max_s``; a success that lasted ``stable_s`` or more before
the next failure forgets the earlier failures, so a transient loss after a long good run is retried
after ``initial_s`` again instead of the maximum (a camera that comes back is picked up at once).
``jitter`` (a fraction, 0 by default) spreads the delays of many peers that failed together.
The supervisor, the driver process, the camera grabber and the MAVLink link all use it.
"""

from __future__ import annotations

import random
import time


class Backoff:
    """Call ``failed()`` when the thing fails (it returns the delay before the next try) and
    ``succeeded()`` when it works again (opened, started); ``failures`` counts the failures in a row."""

    def __init__(self, initial_s: float, max_s: float, *, stable_s: float = 30.0, jitter: float = 0.0) -> None:
        if not 0 < initial_s <= max_s:
            raise ValueError(f"back-off needs 0 < initial_s <= max_s, got {initial_s} and {max_s}")
        if not 0 <= jitter < 1:
            raise ValueError(f"back-off jitter is a fraction in [0, 1), got {jitter}")
        self.initial_s = initial_s
        self.max_s = max_s
        self.stable_s = stable_s
        self.jitter = jitter
        self.failures = 0
        self._up_since: float | None = None

    def succeeded(self, now: float | None = None) -> None:
        """The thing works from ``now`` on (monotonic seconds); the stable period starts here."""
        if self._up_since is None:
            self._up_since = time.monotonic() if now is None else now

    def failed(self, now: float | None = None) -> float:
        """One more failure at ``now``: the seconds to wait before the next try."""
        now = time.monotonic() if now is None else now
        if self._up_since is not None and now - self._up_since >= self.stable_s:
            self.failures = 0
        self._up_since = None
        self.failures += 1
        delay = min(self.initial_s * 2 ** min(self.failures - 1, 62), self.max_s)
        if self.jitter:
            delay *= 1 - self.jitter * random.random()
        return delay

    def reset(self) -> None:
        self.failures = 0
        self._up_since = None

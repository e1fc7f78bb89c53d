"""Log lines that cannot flood: a warning that may repeat per frame or per packet is written once
per window and the repeats are counted into the next line ("... 212 more in the last 10 s").

``RateLimitedLog`` is for call sites that know a message repeats (keyed by the message's format
string, or an explicit key). ``FloodFilter`` is the safety net every runtime process installs on
its log handler: any one message (logger + format string) beyond a short burst per window is held
back and counted the same way, so a loop that logs per frame shows as a few lines, not thousands.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Hashable

WINDOW_S = 10.0
FLOOD_BURST = 5  # lines of one message per window the filter lets through before it counts instead


class RateLimiter:
    """Per key: the first ``burst`` events of a window pass; the rest are counted. ``allow`` says
    whether this one passes and how many were held back since the last that passed."""

    def __init__(self, window_s: float = WINDOW_S, burst: int = 1) -> None:
        self.window_s = window_s
        self.burst = burst
        self._windows: dict[Hashable, list] = {}  # key -> [window start, passed, held back]

    def allow(self, key: Hashable, now: float | None = None) -> tuple[bool, int]:
        now = time.monotonic() if now is None else now
        window = self._windows.get(key)
        if window is None or now - window[0] >= self.window_s:
            held = window[2] if window is not None else 0
            self._windows[key] = [now, 1, 0]
            return True, held
        if window[1] < self.burst:
            window[1] += 1
            held, window[2] = window[2], 0
            return True, held
        window[2] += 1
        return False, 0

    def held_back(self) -> int:
        """Events counted but not yet reported, all keys together."""
        return sum(window[2] for window in self._windows.values())


def more_note(held: int, window_s: float) -> str:
    return f" (... {held} more in the last {window_s:g} s)" if held else ""


class RateLimitedLog:
    """A logger wrapper: ``limited.warning("bad packet from %s", addr)`` logs the first of a window
    and counts the rest into the next line that passes."""

    def __init__(self, logger: logging.Logger, window_s: float = WINDOW_S, burst: int = 1) -> None:
        self.logger = logger
        self.limiter = RateLimiter(window_s, burst)

    def log(self, level: int, msg: str, *args: object, key: Hashable | None = None) -> bool:
        """Log unless limited; True when the line was written."""
        passed, held = self.limiter.allow(msg if key is None else key)
        if passed:
            self.logger.log(level, msg + more_note(held, self.limiter.window_s).replace("%", "%%"), *args)
        return passed

    def warning(self, msg: str, *args: object, key: Hashable | None = None) -> bool:
        return self.log(logging.WARNING, msg, *args, key=key)

    def error(self, msg: str, *args: object, key: Hashable | None = None) -> bool:
        return self.log(logging.ERROR, msg, *args, key=key)

    def info(self, msg: str, *args: object, key: Hashable | None = None) -> bool:
        return self.log(logging.INFO, msg, *args, key=key)


class FloodFilter(logging.Filter):
    """A handler filter: one message (logger name + format string) at WARNING or above passes
    ``burst`` times per window; the rest are dropped and counted onto the next that passes."""

    def __init__(self, window_s: float = WINDOW_S, burst: int = FLOOD_BURST) -> None:
        super().__init__()
        self.limiter = RateLimiter(window_s, burst)

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.WARNING:
            return True
        passed, held = self.limiter.allow((record.name, record.msg))
        if passed and held:
            record.msg = str(record.msg) + more_note(held, self.limiter.window_s).replace("%", "%%")
        return passed


def install_flood_filter(window_s: float = WINDOW_S, burst: int = FLOOD_BURST) -> None:
    """Give every handler of the root logger its own ``FloodFilter`` (after ``logging.basicConfig``)."""
    for handler in logging.getLogger().handlers:
        if not any(isinstance(f, FloodFilter) for f in handler.filters):
            handler.addFilter(FloodFilter(window_s, burst))

"""Capture time stamps carried by every record that crosses a process boundary.

Both clocks are kept: the monotonic one measures latency across processes on the same host
(CLOCK_MONOTONIC is system-wide), the wall clock relates data to the outside world (logs, GPS).
"""

from __future__ import annotations

import time
from dataclasses import dataclass


@dataclass(frozen=True)
class Stamp:
    """When the data was captured, and its place in its stream (gaps in ``seq`` are drops)."""

    seq: int
    mono_ns: int
    wall_ns: int

    @classmethod
    def now(cls, seq: int) -> "Stamp":
        return cls(seq, time.monotonic_ns(), time.time_ns())

    @classmethod
    def at(cls, seq: int, mono_ns: int) -> "Stamp":
        """A stamp for a capture at monotonic time ``mono_ns`` (a driver's device time stamp),
        its wall time derived from the current offset between the two clocks."""
        return cls(seq, mono_ns, time.time_ns() - (time.monotonic_ns() - mono_ns))

    def age_ms(self) -> float:
        """Milliseconds since capture, by the monotonic clock."""
        return (time.monotonic_ns() - self.mono_ns) / 1e6

"""Which camera frame perception takes next: the newest one, unless it has already waited more
than half a frame interval and the next frame is due within the rest of that interval; then the
next one.

Why: perception is slower than the camera, so the newest frame it finds when it gets free has
waited half a frame interval on average (17 ms at 30 Hz), and that wait is in every message's
capture-to-publication latency. With this rule the expected wait falls to an eighth of an
interval (4 ms at 30 Hz) for an eighth of an interval of idling per frame (about 3 % fewer
frames at 7 frames a second). What the autopilot holds is also fresher on average: its age is the
latency plus half the update period, and the latency falls by more than the period grows.
"""

from __future__ import annotations

import time

from edge_runtime.runtime.shm import LatestRing, Record
from edge_runtime.runtime.stamps import Stamp

WAIT_SHARE = 0.5  # a frame older than this share of the interval waits for the next one
SLACK_S = 0.005  # beyond the next frame's due time (driver jitter) before taking the older one
SMOOTHING = 0.1  # weight of the newest interval measurement


class CameraCadence:
    """The camera's frame interval, measured from the stamps of the frames perception takes."""

    def __init__(self) -> None:
        self.interval_ns: float | None = None
        self._last: Stamp | None = None

    def observe(self, stamp: Stamp) -> None:
        """One frame taken; consecutive stamps (sequence gaps included) refine the interval."""
        last, self._last = self._last, stamp
        if last is None or stamp.seq <= last.seq or stamp.mono_ns <= last.mono_ns:
            return  # first frame, or a restarted driver: its sequence starts again
        measured = (stamp.mono_ns - last.mono_ns) / (stamp.seq - last.seq)
        self.interval_ns = measured if self.interval_ns is None else (
            (1 - SMOOTHING) * self.interval_ns + SMOOTHING * measured)

    def freshest(self, ring: LatestRing, newest: Record) -> Record:
        """``newest``, or the ring's next frame when ``newest`` waited over ``WAIT_SHARE`` of an
        interval and the next arrives before its due time plus ``SLACK_S``. A frame older than a
        whole interval (a late or stalled camera) is taken at once: no next frame is due."""
        if self.interval_ns is None:
            return newest
        age_ns = time.monotonic_ns() - newest.stamp.mono_ns
        if not WAIT_SHARE * self.interval_ns < age_ns < self.interval_ns:
            return newest
        return ring.wait(newest.stamp.seq, (self.interval_ns - age_ns) / 1e9 + SLACK_S) or newest

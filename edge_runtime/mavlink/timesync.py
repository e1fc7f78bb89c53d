"""TIMESYNC: the offset between our monotonic clock and the autopilot's, so OBSTACLE_DISTANCE's
``time_usec`` is the capture time on the autopilot's clock (it can then line the reading up with
its own attitude history).

We send ``tc1 = 0, ts1 = our ns``; the autopilot answers ``tc1 = its ns, ts1 = ours``. The offset
assumes a symmetric path: ``tc1 - (ts1 + now) / 2``; of the recent answers, the one with the
shortest round trip is the least disturbed and is kept.
"""

from __future__ import annotations

from collections import deque

KEEP = 8  # recent answers considered
MAX_RTT_NS = 500_000_000  # an answer slower than this says little about the offset


class TimeSync:
    def __init__(self) -> None:
        self._pending: deque[int] = deque(maxlen=KEEP)
        self._samples: deque[tuple[int, int]] = deque(maxlen=KEEP)  # (rtt_ns, offset_ns)

    def request(self, now_ns: int) -> int:
        """The ``ts1`` of a request to send now."""
        self._pending.append(now_ns)
        return now_ns

    def answer(self, tc1: int, ts1: int, now_ns: int) -> bool:
        """Take an answer to one of our requests; False if it was not ours or too slow."""
        if ts1 not in self._pending:
            return False
        self._pending.remove(ts1)
        rtt = now_ns - ts1
        if not 0 <= rtt <= MAX_RTT_NS:
            return False
        self._samples.append((rtt, tc1 - (ts1 + now_ns) // 2))
        return True

    @property
    def synced(self) -> bool:
        return bool(self._samples)

    @property
    def offset_ns(self) -> int | None:
        """Autopilot time minus ours, from the fastest recent round trip (None before any answer)."""
        return min(self._samples)[1] if self._samples else None

    @property
    def rtt_ns(self) -> int | None:
        return min(self._samples)[0] if self._samples else None

    def to_autopilot_ns(self, mono_ns: int) -> int | None:
        offset = self.offset_ns
        return None if offset is None else mono_ns + offset

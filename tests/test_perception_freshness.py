"""CameraCadence: the camera's interval from the stamps taken; the next frame instead of the newest
only when the newest has waited over half an interval and the next comes in time. Real rings, a
real writer thread; intervals of 200 ms keep the timing margins wide on a busy machine."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator

import pytest

from edge_runtime.perception.freshness import CameraCadence
from edge_runtime.runtime.shm import LatestRing, ring_name, unlink_instance
from edge_runtime.runtime.stamps import Stamp

INTERVAL_NS = 200_000_000


@pytest.fixture
def ring() -> Iterator[LatestRing]:
    instance = f"test_{uuid.uuid4().hex[:10]}"
    ring = LatestRing(ring_name(instance, "camera"), 64, 4, create=True)
    yield ring
    ring.close()
    unlink_instance(instance)


def write_frame(ring: LatestRing, seq: int, age_ns: int = 0) -> None:
    ring.write(seq.to_bytes(8, "little"), Stamp(seq, time.monotonic_ns() - age_ns, time.time_ns()))


def cadence_of(interval_ns: int) -> CameraCadence:
    cadence = CameraCadence()
    cadence.observe(Stamp(0, 10_000_000_000, 0))
    cadence.observe(Stamp(2, 10_000_000_000 + 2 * interval_ns, 0))  # a gap: the interval is per frame
    return cadence


def test_interval_from_stamps_smoothed_and_reset_by_a_restarted_driver() -> None:
    cadence = cadence_of(INTERVAL_NS)
    assert cadence.interval_ns == pytest.approx(INTERVAL_NS)
    cadence.observe(Stamp(3, 10_000_000_000 + 3 * INTERVAL_NS + 100_000_000, 0))  # one 300 ms interval
    assert INTERVAL_NS < cadence.interval_ns < 300_000_000
    before = cadence.interval_ns
    cadence.observe(Stamp(0, 20_000_000_000, 0))  # the driver restarted: seq 0 again, no measurement
    assert cadence.interval_ns == before


def test_a_fresh_frame_is_taken_at_once(ring: LatestRing) -> None:
    write_frame(ring, 5, age_ns=INTERVAL_NS // 5)
    newest = ring.latest()
    started = time.monotonic()
    assert cadence_of(INTERVAL_NS).freshest(ring, newest) is newest
    assert time.monotonic() - started < 0.05


def test_a_stale_frame_gives_way_to_the_next_one(ring: LatestRing) -> None:
    write_frame(ring, 5, age_ns=INTERVAL_NS * 6 // 10)  # next due in 80 ms
    newest = ring.latest()
    writer = threading.Timer(0.04, write_frame, (ring, 6))
    writer.start()
    try:
        taken = cadence_of(INTERVAL_NS).freshest(ring, newest)
    finally:
        writer.join()
    assert taken.stamp.seq == 6


def test_no_next_frame_in_time_keeps_the_newest(ring: LatestRing) -> None:
    write_frame(ring, 5, age_ns=INTERVAL_NS * 9 // 10)  # next due in 20 ms, but none comes
    newest = ring.latest()
    started = time.monotonic()
    assert cadence_of(INTERVAL_NS).freshest(ring, newest) is newest
    assert 0.02 <= time.monotonic() - started < 0.2


def test_a_frame_older_than_an_interval_is_taken_at_once(ring: LatestRing) -> None:
    """A late or stalled camera: no frame is due, waiting would only add latency."""
    write_frame(ring, 5, age_ns=INTERVAL_NS * 3)
    newest = ring.latest()
    started = time.monotonic()
    assert cadence_of(INTERVAL_NS).freshest(ring, newest) is newest
    assert time.monotonic() - started < 0.05


def test_no_interval_yet_takes_the_newest(ring: LatestRing) -> None:
    write_frame(ring, 0, age_ns=INTERVAL_NS * 6 // 10)
    newest = ring.latest()
    assert CameraCadence().freshest(ring, newest) is newest

"""LatestRing: no torn read under a hammering writer process, latest wins, drops counted from seq gaps."""

from __future__ import annotations

import multiprocessing
import time
import uuid
from collections.abc import Iterator

import numpy as np
import pytest

from edge_runtime.runtime.shm import SHM_DIR, DropCounter, LatestRing, ring_name, unlink_instance
from edge_runtime.runtime.stamps import Stamp


@pytest.fixture
def instance() -> Iterator[str]:
    name = f"test_{uuid.uuid4().hex[:10]}"
    yield name
    unlink_instance(name)


def pattern(seq: int, size: int) -> bytes:
    """A payload whose every byte tells which write it came from: a mix of two writes cannot pass."""
    return seq.to_bytes(8, "little") + bytes([seq % 251]) * (size - 8)


def hammer(name: str, seconds: float, size: int) -> None:
    ring = LatestRing(name, size, 2, create=True)
    seq = 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        # lengths vary so a stale length beside a fresh payload would also show
        ring.write(pattern(seq, size - (seq % 7) * 1024), Stamp.now(seq))
        seq += 1
    ring.close()


def test_no_torn_read_under_a_hammering_writer(instance: str) -> None:
    name = ring_name(instance, "camera")
    size = 256 * 1024
    writer = multiprocessing.get_context("spawn").Process(target=hammer, args=(name, 2.0, size))
    writer.start()
    reader = LatestRing.attach(name, timeout_s=30)
    checked, last = 0, -1
    deadline = time.monotonic() + 60
    while writer.is_alive() and time.monotonic() < deadline:
        record = reader.latest(last)
        if record is None:
            continue
        seq = record.stamp.seq
        assert seq > last
        assert len(record.payload) == size - (seq % 7) * 1024
        assert int.from_bytes(record.payload[:8], "little") == seq
        body = np.frombuffer(record.payload, np.uint8, offset=8)
        assert (body == seq % 251).all(), f"torn record {seq}"
        checked, last = checked + 1, seq
    writer.join(10)
    reader.close()
    assert writer.exitcode == 0
    assert checked > 50  # the reader really raced the writer


def test_latest_wins_and_recent_keeps_order(instance: str) -> None:
    name = ring_name(instance, "radar")
    writer = LatestRing(name, 64, 4, create=True)
    reader = LatestRing(name)
    assert reader.latest() is None and reader.recent(3) == [] and reader.last_seq == -1
    for seq in range(10):
        writer.write(f"frame {seq}".encode(), Stamp(seq, 1000 + seq, 2000 + seq))
    newest = reader.latest()
    assert newest is not None and newest.payload == b"frame 9" and newest.stamp == Stamp(9, 1009, 2009)
    assert reader.latest(after_seq=9) is None
    assert [r.stamp.seq for r in reader.recent(3)] == [7, 8, 9]
    assert [r.stamp.seq for r in reader.recent(10)] == [6, 7, 8, 9]  # only the ring's 4 slots remain
    assert reader.wait(after_seq=9, timeout_s=0.05) is None
    writer.write(b"frame 10", Stamp.now(10))
    assert reader.wait(after_seq=9, timeout_s=1.0).payload == b"frame 10"
    reader.close()
    writer.close()


def test_restarted_writer_reattaches_and_continues(instance: str) -> None:
    name = ring_name(instance, "camera")
    first = LatestRing(name, 16, 2, create=True)
    first.write(b"a", Stamp.now(41))
    reader = LatestRing(name)
    first.close()
    second = LatestRing(name, 16, 2, create=True)  # the restarted writer
    assert second.last_seq == 41
    second.write(b"b", Stamp.now(second.last_seq + 1))
    assert reader.latest(41).payload == b"b"  # the reader's old mapping still sees the new writes
    with pytest.raises(ValueError, match="exists with 2 slots of 16 bytes"):
        LatestRing(name, 32, 2, create=True)
    second.close()
    reader.close()


def test_bad_use_is_explained(instance: str) -> None:
    name = ring_name(instance, "perception")
    writer = LatestRing(name, 8, 2, create=True)
    with pytest.raises(ValueError, match="payload of 9 bytes exceeds the slot size of 8 bytes"):
        writer.write(b"123456789", Stamp.now(0))
    with pytest.raises(PermissionError, match="opened for reading"):
        LatestRing(name).write(b"x", Stamp.now(0))
    with pytest.raises(FileNotFoundError, match="did not appear within"):
        LatestRing.attach(ring_name(instance, "nothing"), timeout_s=0.05)
    (SHM_DIR / ring_name(instance, "foreign")).write_bytes(b"not a ring at all, just bytes" * 4)
    with pytest.raises(ValueError, match="not a usv-edge ring"):
        LatestRing(ring_name(instance, "foreign"))
    with pytest.raises(ValueError, match="no '-'"):
        ring_name("a-b", "camera")
    writer.close()


def test_unlink_instance_removes_only_that_instance(instance: str) -> None:
    other = f"{instance}x"
    rings = [LatestRing(ring_name(i, s), 8, 2, create=True) for i in (instance, other) for s in ("camera", "radar")]
    assert unlink_instance(instance) == sorted([ring_name(instance, "camera"), ring_name(instance, "radar")])
    assert (SHM_DIR / ring_name(other, "camera")).exists()
    assert unlink_instance(other) == sorted([ring_name(other, "camera"), ring_name(other, "radar")])
    for ring in rings:
        ring.close()


def test_drop_counter_counts_seq_gaps() -> None:
    counter = DropCounter()
    assert [counter.observe(s) for s in (5, 6, 9, 10, 14)] == [0, 0, 2, 0, 3]
    assert (counter.received, counter.dropped, counter.last_seq) == (5, 5, 14)
    assert counter.observe(0) == 0  # the writer restarted from scratch: a new stream, not a drop
    assert counter.dropped == 5

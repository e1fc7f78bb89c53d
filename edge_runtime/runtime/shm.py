"""``LatestRing``: latest-wins shared memory between one writer process and any number of readers.

Frames cross processes here instead of through pipes: the writer copies a record into the next
slot of a small ring and never waits for anyone; a reader copies out the newest record (or the
few newest, for radar windows) and a slow reader simply misses frames, which it counts from gaps
in the sequence numbers (``DropCounter``), as openpilot does.

Each slot is guarded by a seqlock: the writer makes the slot's counter odd, writes, then makes it
even again; a reader accepts a copy only when the counter was even and unchanged around it, so a
torn record (half old, half new) is never returned. The ring is a file in /dev/shm named
``usv-<instance>-<stream>``, created atomically (a fully initialised file is linked into place),
so a reader never sees a half-made header, and ``unlink_instance`` removes a whole runtime's rings.
"""

from __future__ import annotations

import logging
import mmap
import os
import re
import struct
import time
from dataclasses import dataclass
from pathlib import Path

from edge_runtime.runtime.stamps import Stamp

SHM_DIR = Path("/dev/shm")
MAGIC = b"USVRING1"
HEADER = struct.Struct("<8sIIQQ")  # magic, slots, reserved, slot_bytes, head (records written)
HEADER_BYTES = 64
HEAD_OFFSET = 24
SLOT_HEADER = struct.Struct("<QqqqQ")  # seqlock counter, seq, mono_ns, wall_ns, payload length
SLOT_HEADER_BYTES = 64
POLL_S = 0.001  # wait() polls: 1 ms bounds the added latency; ~3 % of a core per waiting reader
READ_ATTEMPTS = 1000  # a writer lapping a reader this often means the reader cannot keep up at all
INSTANCE_PATTERN = re.compile(r"[A-Za-z0-9_.]+")  # no '-': "usv-<instance>-" must be an unambiguous prefix
STREAM_PATTERN = re.compile(r"[A-Za-z0-9_.-]+")

log = logging.getLogger(__name__)
_REPORTED: set[str] = set()  # ring problems already logged by this process


@dataclass(frozen=True)
class Record:
    """One record copied out of a ring: its capture stamp and its bytes."""

    stamp: Stamp
    payload: bytes


def ring_name(instance: str, stream: str) -> str:
    """``usv-<instance>-<stream>``; streams: camera, radar, perception, health-<process>."""
    if not INSTANCE_PATTERN.fullmatch(instance):
        raise ValueError(f"runtime instance {instance!r} must be letters, digits, '_' or '.' (no '-')")
    if not STREAM_PATTERN.fullmatch(stream):
        raise ValueError(f"stream {stream!r} must be letters, digits, '_', '.' or '-'")
    return f"usv-{instance}-{stream}"


def unlink_instance(instance: str) -> list[str]:
    """Remove every ring of one runtime instance (after it stopped or crashed); the names removed."""
    prefix = ring_name(instance, "x")[:-1]
    removed = []
    for path in SHM_DIR.glob(prefix + "*"):
        try:
            path.unlink()
            removed.append(path.name)
        except FileNotFoundError:
            pass
    return sorted(removed)


OWNED_INSTANCE = re.compile(r"\.?usv-[A-Za-z0-9_.]*?_pid(?P<pid>\d+)(?:[_.][A-Za-z0-9_.]*)?-")


def owned_instance(owner: str, pid: int) -> str:
    """An instance name that carries the pid of the process owning its rings (``<owner>_pid<pid>``),
    so that a later run can tell rings left by a dead runtime from those of a live one."""
    return f"{owner}_pid{pid}"


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def unlink_dead_instances() -> list[str]:
    """Remove the rings (and half-made ring files) of every ``owned_instance`` whose owner is no
    longer alive: a runtime killed with SIGKILL cannot clean up after itself, and its rings would
    hold /dev/shm (tens of MB) until the next reboot. The names removed."""
    removed = []
    for path in SHM_DIR.iterdir():
        owner = OWNED_INSTANCE.match(path.name)
        if owner is None or pid_alive(int(owner["pid"])):
            continue
        try:
            path.unlink()
            removed.append(path.name)
        except (FileNotFoundError, PermissionError):  # gone meanwhile, or another user's
            pass
    return sorted(removed)


def _slot_stride(slot_bytes: int) -> int:
    return (SLOT_HEADER_BYTES + slot_bytes + 63) // 64 * 64


def ring_bytes(slot_bytes: int, slots: int) -> int:
    """The size of a ring's file: what it takes of /dev/shm."""
    return HEADER_BYTES + slots * _slot_stride(slot_bytes)


class LatestRing:
    """One writer (``create=True``), any number of readers; see the module docstring.

    A writer that finds the ring already there (it was restarted) attaches to it and keeps the
    readers' mapping; ``last_seq`` lets it continue the sequence. Readers take the geometry from
    the ring itself, so their ``slot_bytes``/``slots`` arguments are ignored.
    """

    def __init__(self, name: str, slot_bytes: int = 0, slots: int = 4, *, create: bool = False) -> None:
        if not STREAM_PATTERN.fullmatch(name):
            raise ValueError(f"ring name {name!r} must be letters, digits, '_', '.' or '-'")
        self.name = name
        self.path = SHM_DIR / name
        self._writer = create
        if create:
            if slot_bytes <= 0 or slots < 2:
                raise ValueError(f"ring {name}: slot_bytes must be > 0 and slots >= 2, got {slot_bytes} and {slots}")
            self._create(slot_bytes, slots)
        fd = os.open(self.path, os.O_RDWR if create else os.O_RDONLY)
        try:
            size = os.fstat(fd).st_size
            if size < HEADER_BYTES:
                raise ValueError(f"ring {self.path}: {size} bytes is too small to be a ring (corrupt or foreign file)")
            self._mm = mmap.mmap(fd, size, access=mmap.ACCESS_WRITE if create else mmap.ACCESS_READ)
        finally:
            os.close(fd)
        magic, self.slots, _, self.slot_bytes, _ = HEADER.unpack_from(self._mm, 0)
        stride = _slot_stride(self.slot_bytes)
        if magic != MAGIC or size != HEADER_BYTES + self.slots * stride:
            self._mm.close()
            raise ValueError(f"ring {self.path}: not a usv-edge ring (magic {magic!r}, {size} bytes)")
        if create and (self.slot_bytes, self.slots) != (slot_bytes, slots):
            self._mm.close()
            raise ValueError(
                f"ring {self.path} exists with {self.slots} slots of {self.slot_bytes} bytes, not {slots} of "
                f"{slot_bytes}: another runtime uses this instance name, or a stale ring was left; remove it"
            )
        self._stride = stride

    def _create(self, slot_bytes: int, slots: int) -> None:
        """Initialise under a temporary name, then link into place: readers never see half a header."""
        if self.path.exists():
            return
        size = ring_bytes(slot_bytes, slots)
        temporary = SHM_DIR / f".{self.name}.{os.getpid()}.tmp"
        fd = os.open(temporary, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            try:
                os.posix_fallocate(fd, 0, size)  # reserve now: a full tmpfs later would be a SIGBUS
            except OSError as error:
                raise OSError(
                    f"ring {self.name}: cannot reserve {size / 1e6:.1f} MB in {SHM_DIR} ({error.strerror}); "
                    "free shared memory or lower the camera size"
                ) from None
            os.pwrite(fd, HEADER.pack(MAGIC, slots, 0, slot_bytes, 0), 0)
            try:
                os.link(temporary, self.path)
            except FileExistsError:
                pass  # another writer of the same ring won the race; attach to its ring
        finally:
            os.close(fd)
            temporary.unlink(missing_ok=True)

    @classmethod
    def attach(cls, name: str, timeout_s: float) -> "LatestRing":
        """A reader of a ring its writer may not have created yet; FileNotFoundError after the timeout."""
        deadline = time.monotonic() + timeout_s
        reader = RingReader(name)
        while (ring := reader.ring()) is None:
            if time.monotonic() >= deadline:
                raise FileNotFoundError(f"ring {SHM_DIR / name} did not appear within {timeout_s:g} s: is its "
                                        f"writer running?{' ' + reader.problem if reader.problem else ''}")
            time.sleep(0.02)
        return ring

    # --- writer -----------------------------------------------------------------------------

    def write(self, payload: bytes | memoryview, stamp: Stamp) -> None:
        """Copy one record into the next slot; never blocks."""
        if not self._writer:
            raise PermissionError(f"ring {self.name} was opened for reading; only its writer (create=True) writes")
        view = memoryview(payload).cast("B")
        if view.nbytes > self.slot_bytes:
            raise ValueError(
                f"ring {self.name}: payload of {view.nbytes} bytes exceeds the slot size of {self.slot_bytes} bytes"
            )
        head = self._head()
        offset = HEADER_BYTES + (head % self.slots) * self._stride
        lock = struct.unpack_from("<Q", self._mm, offset)[0]
        lock += 1 if lock % 2 == 0 else 2  # odd: being written (a writer killed mid-write left it odd)
        struct.pack_into("<Q", self._mm, offset, lock)
        struct.pack_into("<qqqQ", self._mm, offset + 8, stamp.seq, stamp.mono_ns, stamp.wall_ns, view.nbytes)
        start = offset + SLOT_HEADER_BYTES
        self._mm[start : start + view.nbytes] = view
        struct.pack_into("<Q", self._mm, offset, lock + 1)
        struct.pack_into("<Q", self._mm, HEAD_OFFSET, head + 1)

    # --- readers ----------------------------------------------------------------------------

    def _head(self) -> int:
        return struct.unpack_from("<Q", self._mm, HEAD_OFFSET)[0]

    def _read_slot(self, index: int) -> Record | None:
        """The slot's record, or None when it was being written during the copy (torn)."""
        offset = HEADER_BYTES + index * self._stride
        before, seq, mono_ns, wall_ns, length = SLOT_HEADER.unpack_from(self._mm, offset)
        if before % 2 or length > self.slot_bytes:
            return None
        start = offset + SLOT_HEADER_BYTES
        payload = self._mm[start : start + length]
        if struct.unpack_from("<Q", self._mm, offset)[0] != before:
            return None
        return Record(Stamp(seq, mono_ns, wall_ns), payload)

    @property
    def last_seq(self) -> int:
        """Sequence number of the newest record, -1 for an empty ring."""
        newest = self.latest()
        return -1 if newest is None else newest.stamp.seq

    def _slot_seq(self, index: int) -> int | None:
        """The slot's seq from its header alone, None while it is being written."""
        counter, seq = struct.unpack_from("<Qq", self._mm, HEADER_BYTES + index * self._stride)
        return None if counter % 2 else seq

    def latest(self, after_seq: int = -1) -> Record | None:
        """The newest record if its seq is greater than ``after_seq``, copied out; else None (found
        from the slot's header, without copying the payload: a waiting reader polls this)."""
        for _ in range(READ_ATTEMPTS):
            head = self._head()
            if head == 0:
                return None
            newest = (head - 1) % self.slots
            seq = self._slot_seq(newest)
            if seq is not None and seq <= after_seq:
                return None
            record = self._read_slot(newest)
            if record is not None:
                return record if record.stamp.seq > after_seq else None
        return None

    def recent(self, count: int) -> list[Record]:
        """Up to ``count`` newest records (at most ``slots``), oldest first."""
        for _ in range(READ_ATTEMPTS):
            head = self._head()
            records: list[Record] = []
            for back in range(min(count, self.slots, head)):
                record = self._read_slot((head - 1 - back) % self.slots)
                if record is None or (records and record.stamp.seq >= records[-1].stamp.seq):
                    break  # overwritten by a newer write during this read: older ones are gone
                records.append(record)
            if records or head == 0 or count <= 0:
                return records[::-1]
        return []

    def wait(self, after_seq: int, timeout_s: float) -> Record | None:
        """Block (polling every millisecond) until a record newer than ``after_seq``, or None at the timeout."""
        deadline = time.monotonic() + timeout_s
        while True:
            record = self.latest(after_seq)
            if record is not None or time.monotonic() >= deadline:
                return record
            time.sleep(POLL_S)

    def close(self) -> None:
        self._mm.close()

    def unlink(self) -> None:
        self.path.unlink(missing_ok=True)

    def __enter__(self) -> "LatestRing":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RingReader:
    """The one way to read a ring whose writer may not have created it yet: it starts later, is
    restarting, or is off under this configuration (the vessel ring without a bridge).

    ``ring()`` looks for the ring at most every ``retry_s`` and keeps it once attached. A file that
    is there but not a ring of ours (foreign, or a stale ring of another geometry) is reported once
    per distinct error in ``problem`` and logged, then looked at again later; it never raises.
    """

    def __init__(self, name: str, retry_s: float = 0.0) -> None:
        self.name = name
        self.retry_s = retry_s
        self.problem = ""
        self._ring: LatestRing | None = None
        self._next_try = 0.0

    def ring(self) -> LatestRing | None:
        """The attached ring, or None while it is not (yet) there."""
        if self._ring is None and time.monotonic() >= self._next_try:
            self._next_try = time.monotonic() + self.retry_s
            try:
                self._ring = LatestRing(self.name)
                self.problem = ""
            except FileNotFoundError:
                pass
            except ValueError as error:
                self.problem = str(error)
                if self.problem not in _REPORTED:  # once per process: one-shot readers see it every time
                    _REPORTED.add(self.problem)
                    log.warning("%s; will look again", error)
        return self._ring

    def close(self) -> None:
        if self._ring is not None:
            self._ring.close()
            self._ring = None

    def __enter__(self) -> "RingReader":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class DropCounter:
    """Frames a reader never saw, from gaps in the sequence numbers it did see."""

    def __init__(self) -> None:
        self.last_seq = -1
        self.received = 0
        self.dropped = 0

    def observe(self, seq: int) -> int:
        """Count one received record; returns how many were missed just before it."""
        missed = seq - self.last_seq - 1 if self.received and seq > self.last_seq else 0
        self.received += 1
        self.dropped += missed
        self.last_seq = seq
        return missed

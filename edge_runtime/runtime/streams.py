"""THE stream table: every shared-memory ring between processes, what it carries, who writes it
and who reads it (the third table beside runtime/processes.py and topics.py).

A stream is one ``LatestRing`` named ``usv-<instance>-<stream>`` (runtime/shm.py): one writing
process, any number of readers, latest wins. A process opens its streams only through this table
(``open_writer``, ``reader``), so no ring name is typed anywhere else; ``check_streams`` runs before
anything is spawned and refuses a configuration where a process reads a stream nobody writes, two
processes would write one, or the rings would not fit in shared memory. docs/interfaces.md's ring
section is generated from this table (``ring_section``) and a test keeps the two equal.

To add a consumer: add its process name to the stream's ``readers`` and read it with ``reader``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from edge_runtime.config import RuntimeConfig
from edge_runtime.runtime.shm import SHM_DIR, LatestRing, RingReader, ring_bytes, ring_name


@dataclass(frozen=True)
class Stream:
    name: str  # the ring is usv-<instance>-<name>
    record: str  # the record type it carries
    codec: str  # the functions that encode and decode one record
    slots: int
    slot_bytes: int | Callable[[RuntimeConfig], int]  # the largest record (under this configuration)
    writers: tuple[str, ...]  # the processes that may write it; under one configuration at most one runs
    readers: tuple[str, ...]  # processes that cannot work without it
    optional_readers: tuple[str, ...]  # processes that use it when its writer runs (off under some configs)
    written: Callable[[RuntimeConfig], bool]  # whether its writer writes it under this configuration
    history: int  # records a reader reads back at most (slots must hold them)
    description: str

    def slot_size(self, config: RuntimeConfig | None) -> int:
        if isinstance(self.slot_bytes, int):
            return self.slot_bytes
        if config is None:
            raise ValueError(f"stream {self.name} is sized from the configuration: pass it")
        return self.slot_bytes(config)


def _camera_bytes(config: RuntimeConfig) -> int:
    from edge_runtime.interfaces.records import camera_record_bytes

    return camera_record_bytes(config.camera.width, config.camera.height)


def _radar_bytes(config: RuntimeConfig) -> int:
    from edge_runtime.interfaces.records import radar_record_bytes

    return radar_record_bytes(config.radar.max_points)


def _perception_bytes(config: RuntimeConfig) -> int:
    from edge_runtime.interfaces.messages import perception_record_bytes
    from edge_runtime.perception.grid import GridSpec

    spec = GridSpec(config.grid.cell_m, config.grid.ahead_m, config.grid.side_m)
    return perception_record_bytes(spec.rows, spec.cols)


VESSEL_SLOT_BYTES = 4096
HEALTH_SLOT_BYTES = 64 * 1024
RADAR_HISTORY = 5 + 4  # the most radar frames a model accumulates (5), plus a few: the window picks by time

CAMERA = Stream("camera", "CameraFrame", "records.encode_camera / decode_camera", 4, _camera_bytes,
                ("sensors", "camera"), (), ("perception", "publisher", "recorder"),
                lambda c: c.camera.driver != "none", 4,
                "every camera frame at [camera] width x height, BGR, with its capture stamp (and calibration "
                "from sim and replay); the publisher draws its preview on it, the recorder keeps it")
RADAR = Stream("radar", "RadarFrame", "records.encode_radar / decode_radar", 16, _radar_bytes,
               ("sensors", "radar"), (), ("perception", "recorder"),
               lambda c: c.radar.driver != "none", RADAR_HISTORY,
               "every radar frame, up to [radar] max_points WaterScenes columns; perception reads a window "
               "of the newest before each image")
PERCEPTION = Stream("perception", "PerceptionFrame", "messages.encode_perception / decode_perception", 4,
                    _perception_bytes, ("perception",), ("publisher", "mavlink"), (),
                    lambda c: True, 1,
                    "one record per processed frame: the detections JSON and the drivable grid binary")
VESSEL = Stream("vessel", "PoseRecord", "PoseRecord.to_json / from_json", 2, VESSEL_SLOT_BYTES,
                ("mavlink",), (), ("publisher",),
                lambda c: True, 1,
                "the autopilot's newest pose (position, heading, speed) as the bridge heard it; the publisher "
                "georeferences the detections with it")
HEALTH = Stream("health-<process>", "health record (JSON)", "HealthReporter.publish / read_health", 2,
                HEALTH_SLOT_BYTES, ("<process>",), ("supervisor",), ("publisher",),
                lambda c: True, 1,
                "one per process (and the supervisor): state, reason, counters, rates, latency, CPU, memory")

STREAMS: tuple[Stream, ...] = (CAMERA, RADAR, PERCEPTION, VESSEL, HEALTH)
DATA_STREAMS: tuple[Stream, ...] = tuple(s for s in STREAMS if s is not HEALTH)  # one ring each


class StreamError(ValueError):
    """The streams cannot work under this configuration; the message says what to change."""


def health_ring(instance: str, process: str) -> str:
    """The ring of one process's health records."""
    return ring_name(instance, f"health-{process}")


def open_writer(stream: Stream, instance: str, config: RuntimeConfig | None = None) -> LatestRing:
    """The writing end of a data stream, sized from the table (and ``config``, for the streams whose
    records grow with it: camera, radar, perception)."""
    return LatestRing(ring_name(instance, stream.name), stream.slot_size(config), stream.slots, create=True)


def reader(stream: Stream, instance: str, retry_s: float = 0.0) -> RingReader:
    """A reader of a data stream, attaching whenever its writer has created it."""
    return RingReader(ring_name(instance, stream.name), retry_s)


def attach(stream: Stream, instance: str, timeout_s: float) -> LatestRing:
    """A data stream's ring, waiting up to ``timeout_s`` for its writer to create it (tools, tests)."""
    return LatestRing.attach(ring_name(instance, stream.name), timeout_s)


def reads(process: str) -> tuple[Stream, ...]:
    """The data streams a process reads (needed or when present)."""
    return tuple(s for s in DATA_STREAMS if process in s.readers + s.optional_readers)


def writes(process: str) -> tuple[Stream, ...]:
    return tuple(s for s in DATA_STREAMS if process in s.writers)


def check_streams(config: RuntimeConfig, running: Iterable[str], free_bytes: int | None = None) -> int:
    """Refuse a configuration whose streams cannot work; the shared memory the rings take (bytes).

    ``running``: the names of the processes enabled under ``config``; ``free_bytes``: room left in
    /dev/shm (measured when None).
    """
    running = set(running)
    written: set[str] = set()
    total = 0
    for stream in DATA_STREAMS:
        writers = [w for w in stream.writers if w in running] if stream.written(config) else []
        if len(writers) > 1:
            raise StreamError(f"stream {stream.name}: written by {' and '.join(writers)} at once; a ring has one "
                              "writer (see the process table's enabled rules)")
        needing = [r for r in stream.readers if r in running]
        if needing and not writers:
            raise StreamError(
                f"{config.origin}: stream {stream.name} is read by {', '.join(needing)} but none of its writers "
                f"({', '.join(stream.writers)}) writes it under this configuration: enable one")
        if stream.slots < max(2, stream.history):
            raise StreamError(f"stream {stream.name}: {stream.slots} slots cannot hold the {stream.history} "
                              "records its readers read back")
        if writers:
            written.add(stream.name)
            total += ring_bytes(stream.slot_size(config), stream.slots)
    for process in sorted(running):
        wanted = [s.name for s in reads(process)]
        if wanted and not written.intersection(wanted):
            raise StreamError(f"{config.origin}: {process} reads {' or '.join(wanted)} and none of them is written "
                              "under this configuration: enable a camera or a radar driver")
    total += (len(running) + 1) * ring_bytes(HEALTH_SLOT_BYTES, HEALTH.slots)  # and the supervisor's
    if free_bytes is None:
        stats = os.statvfs(SHM_DIR)
        free_bytes = stats.f_bavail * stats.f_frsize
    if total > free_bytes:
        raise StreamError(f"the rings need {total / 1e6:.1f} MB of shared memory but {SHM_DIR} has "
                          f"{free_bytes / 1e6:.1f} MB free: lower [camera] width/height or [radar] max_points, "
                          "or enlarge /dev/shm")
    return total


DOC_BEGIN = "<!-- the stream table: generated from edge_runtime/runtime/streams.py by `python -m edge_runtime.runtime.streams` -->"
DOC_END = "<!-- end of the stream table -->"


def ring_section() -> str:
    """The stream table as the Markdown table of docs/interfaces.md."""
    rows = ["| stream | record | codec | slots | writer | readers | what |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for s in STREAMS:
        readers = ", ".join(list(s.readers) + [f"{r} (when present)" for r in s.optional_readers])
        rows.append(f"| `{s.name}` | `{s.record}` | `{s.codec}` | {s.slots} | {' or '.join(s.writers)} | "
                    f"{readers} | {s.description} |")
    return "\n".join(rows) + "\n"


def with_ring_section(doc: str) -> str:
    """``doc`` with the text between ``DOC_BEGIN`` and ``DOC_END`` replaced by ``ring_section()``."""
    head, begin, rest = doc.partition(DOC_BEGIN)
    _, end, tail = rest.partition(DOC_END)
    if not begin or not end:
        raise ValueError(f"the document has no stream table markers: put {DOC_BEGIN!r} and {DOC_END!r} around it")
    return f"{head}{DOC_BEGIN}\n{ring_section()}{DOC_END}{tail}"


if __name__ == "__main__":  # regenerate the table in docs/interfaces.md after changing STREAMS
    import sys
    from pathlib import Path

    doc_path = Path(sys.argv[1] if len(sys.argv) > 1 else "docs/interfaces.md")
    doc_path.write_text(with_ring_section(doc_path.read_text()))
    print(f"{doc_path}: stream table regenerated")

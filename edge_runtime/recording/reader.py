"""Reading a recording back with the ``mcap`` reader: every channel decoded by its schema's own
decoder (protobuf for the Foxglove schemas, JSON, and the runtime's decoders for its own messages).

A file cut short (the recorder killed mid-write: no summary, a torn last chunk) is read in order
up to the last whole chunk; ``Recording.truncated`` says it happened and where.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap_protobuf.decoder import DecoderFactory

from edge_runtime.interfaces.messages import decode_detections, decode_grid, decode_status
from edge_runtime.waterscenes.schema import RadarPoints

# channels whose payload is a runtime message: the runtime's own decoder reads it
RUNTIME_DECODERS: dict[str, Callable[[bytes], Any]] = {
    "/usv/detections": decode_detections, "/usv/drivable_grid": decode_grid, "/status": decode_status,
}

log = logging.getLogger(__name__)


class RecordingError(ValueError):
    """A path that holds no readable recording; says which and why."""


@dataclass
class RecordedMessage:
    topic: str
    log_time_ns: int
    schema: str
    data: bytes
    decoded: Any


@dataclass
class Recording:
    """The files of one recording and what reading them found."""

    files: list[Path]
    truncated: list[str] = field(default_factory=list)  # of the last pass: "<file>: <why>, after N messages"

    @classmethod
    def at(cls, path: Path | str) -> "Recording":
        path = Path(path)
        if path.is_dir():
            files = sorted(path.glob("*.mcap"))
            if not files:
                raise RecordingError(f"{path}: no .mcap files in this folder")
        elif path.is_file():
            files = [path]
        else:
            raise RecordingError(f"{path}: no such file or folder")
        return cls(files)

    def messages(self, topics: set[str] | None = None, decode: bool = True) -> Iterator[RecordedMessage]:
        """Every message of every file, in the order written (the recorder writes each as it arrives,
        at its capture time: streams of different latency interleave a little out of time order)."""
        factory = DecoderFactory()
        decoders: dict[int, Callable[[bytes], Any]] = {}
        self.truncated.clear()  # of this pass: a second pass over a torn file finds it once again
        for path in self.files:
            count = 0
            with open(path, "rb") as stream:
                reader = NonSeekingReader(stream, validate_crcs=True)
                try:
                    # in file order: sorting by log time would read a whole file before the first message
                    # (and lose all of one whose end is torn)
                    for schema, channel, message in reader.iter_messages(topics=list(topics) if topics else None,
                                                                         log_time_order=False):
                        decoded = None
                        if decode:
                            if channel.id not in decoders:
                                decoders[channel.id] = _decoder(factory, schema, channel)
                            decoded = decoders[channel.id](message.data)
                        count += 1
                        yield RecordedMessage(channel.topic, message.log_time, schema.name if schema else "",
                                              message.data, decoded)
                except (McapError, EOFError, ValueError) as error:
                    self.truncated.append(f"{path.name}: {type(error).__name__}: {error}, after {count} messages")
                    log.warning("recording %s ends early after %d messages (%s): a torn last chunk, as a kill "
                                "leaves it", path, count, error)
            decoders.clear()  # channel ids are per file


def _decoder(factory: DecoderFactory, schema: Any, channel: Any) -> Callable[[bytes], Any]:
    if channel.topic in RUNTIME_DECODERS:
        return RUNTIME_DECODERS[channel.topic]
    if channel.message_encoding == "json":
        return json.loads
    decoder = factory.decoder_for(channel.message_encoding, schema)
    if decoder is None:
        raise RecordingError(f"channel {channel.topic}: no decoder for encoding {channel.message_encoding!r}")
    return decoder


def radar_points(cloud: Any) -> RadarPoints:
    """The radar frame of a recorded ``foxglove.PointCloud`` (every field float64, WaterScenes names)."""
    import numpy as np

    names = tuple(f.name for f in cloud.fields)
    stride = cloud.point_stride
    if stride != 8 * len(names) or any(f.offset != 8 * i for i, f in enumerate(cloud.fields)):
        raise RecordingError(f"radar point cloud: fields {names} at stride {stride} are not packed float64 columns")
    data = np.frombuffer(cloud.data, "<f8").reshape(-1, len(names)).copy()
    return RadarPoints(data, names)

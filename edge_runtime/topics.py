"""THE topic table: every zenoh key the runtime serves, with its rate, encoding and schema.

Keys are ``<prefix>/<suffix>``; the prefix is ``[zenoh] prefix`` (default
``usv/<vessel>/perception``). docs/interfaces.md documents each one; a test checks that the doc
and this table agree, so adding a key here without documenting it fails the suite.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from edge_runtime.interfaces import messages

PUT, LIVELINESS, QUERYABLE = "put", "liveliness", "queryable"


@dataclass(frozen=True)
class Topic:
    suffix: str  # the key below the prefix
    kind: str  # PUT (a stream), LIVELINESS (a token) or QUERYABLE (request/response)
    rate: str  # how often, and which config field sets it
    encoding: str  # the zenoh encoding sent with each sample ("" for a liveliness token)
    schema: str  # the message class in edge_runtime.interfaces.messages, or the payload format
    decode: Callable[[bytes], Any] | None  # the typed decoder; None where the payload is opaque
    producer: str  # the process that serves it
    description: str


TOPICS: tuple[Topic, ...] = (
    Topic("detections", PUT, "every processed camera frame (camera rate, up to the model's speed); "
          "every radar frame while the camera is lost", "application/json;usv-edge/detections/1", "DetectionsMsg",
          messages.decode_detections, "publisher", "detected objects with radar or water-plane range and bearing"),
    Topic("drivable_grid", PUT, "with every detections message", "application/octet-stream;usv-edge/grid/1",
          "GridMsg", messages.decode_grid, "publisher",
          "free / occupied / unknown cells on the water plane, body frame, compact binary"),
    Topic("preview", PUT, "outputs.preview_hz (default 2 Hz; 0 = off)", "image/jpeg", "JPEG image", None,
          "publisher", "the camera image with boxes and ranges drawn, outputs.preview_width pixels wide"),
    Topic("status", PUT, "outputs.status_hz (default 1 Hz)", "application/json;usv-edge/status/1", "StatusMsg",
          messages.decode_status, "publisher",
          "overall health, degraded reasons, per-component rates, latency, frames skipped and lost, CPU and memory"),
    Topic("alive", LIVELINESS, "a token held while the runtime runs", "", "liveliness token", None, "publisher",
          "appears (PUT) when the runtime starts and vanishes (DELETE) when it stops or dies"),
    Topic("info", QUERYABLE, "on request (session.get)", "application/json;usv-edge/info/1", "InfoMsg",
          messages.decode_info, "publisher", "the running configuration and the model's metadata"),
)
TOPIC_BY_SUFFIX: dict[str, Topic] = {t.suffix: t for t in TOPICS}


ANY_VESSEL_PREFIX = "usv/*/perception"  # what a dashboard subscribes to when it is not told which vessel


def default_prefix(vessel: str) -> str:
    return f"usv/{vessel}/perception"


def check_prefix(prefix: str) -> str:
    """A prefix to publish under: slash-separated chunks, no wildcards, no empty chunk."""
    chunks = prefix.split("/")
    if not prefix or any(not c or c in ("*", "**") or any(ch in c for ch in "*$?#") for c in chunks):
        raise ValueError(
            f"zenoh prefix {prefix!r} is not a concrete key expression: use non-empty chunks separated by "
            f"single slashes, no leading or trailing slash and no wildcards, e.g. 'usv/vessel-1/perception'"
        )
    return prefix


def key(prefix: str, suffix: str) -> str:
    """The full key of a topic, e.g. ``usv/vessel-1/perception/detections``."""
    if suffix not in TOPIC_BY_SUFFIX:
        raise KeyError(f"no topic {suffix!r}; topics are {sorted(TOPIC_BY_SUFFIX)}")
    return f"{prefix}/{suffix}"


def topic_of(key_expr: str) -> Topic | None:
    """The topic a received key belongs to (by its last chunk), or None for a foreign key."""
    return TOPIC_BY_SUFFIX.get(str(key_expr).rsplit("/", 1)[-1])

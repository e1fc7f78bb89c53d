"""The runtime's zenoh topics as a dashboard reads them: one session, every key under a prefix,
each payload decoded by its topic's own decoder (topics.py), drained by the caller's loop.

Samples wait in a bounded ring (the oldest dropped, counted), so a slow dashboard never holds
zenoh or the publisher back. ``runtime_info`` asks the ``info`` queryable once for the camera
size and mounting, which the views need to place boxes and sensors.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from edge_runtime import topics
from edge_runtime.config import ZenohConfig
from edge_runtime.interfaces.messages import InfoMsg, MessageError, decode_info
from edge_runtime.outputs.zenoh_session import zenoh_config

RING_SAMPLES = 256
INFO_TIMEOUT_S = 2.0
INFO_RETRY_S = 5.0

log = logging.getLogger(__name__)


@dataclass
class Sample:
    """One received message: its topic suffix, the raw payload and, where the topic has one, the
    decoded message (None for the JPEG preview or when decoding failed)."""

    suffix: str
    payload: bytes
    message: Any
    arrival_ns: int  # time.time_ns() at arrival


def local_endpoints(section: ZenohConfig) -> list[str]:
    """Where a process on the runtime's own computer reaches its zenoh session: the listen
    endpoints with a wildcard host made loopback, else (a runtime that only dials out) its connect
    endpoints."""
    endpoints = [e.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:") for e in section.listen]
    return endpoints or list(section.connect)


class RuntimeFeed:
    """A zenoh session subscribed to ``<prefix>/**``; ``drain()`` returns what arrived."""

    def __init__(self, connect: Sequence[str], prefix: str) -> None:
        if not connect:
            raise ValueError("no zenoh endpoint to connect to: give --connect tcp/HOST:7447 or set [zenoh] listen")
        self.prefix = prefix
        self.connect = list(connect)
        self.bad = 0
        try:
            self.session = zenoh.open(zenoh_config("peer", (), self.connect, False))
        except zenoh.ZError as error:
            raise RuntimeError(f"cannot open a zenoh session to {', '.join(self.connect)}: {error}") from None
        self.subscriber = self.session.declare_subscriber(f"{prefix}/**", zenoh.handlers.RingChannel(RING_SAMPLES))
        self.info: InfoMsg | None = None
        self._next_info = 0.0

    def drain(self) -> list[Sample]:
        samples = []
        while (sample := self.subscriber.try_recv()) is not None:
            topic = topics.topic_of(sample.key_expr)
            if topic is None:
                continue
            payload = sample.payload.to_bytes()
            message = None
            if topic.decode is not None:
                try:
                    message = topic.decode(payload)
                except MessageError as error:
                    self.bad += 1
                    if self.bad == 1 or self.bad % 100 == 0:
                        log.warning("dashboard: %d undecodable messages so far, the latest on %s: %s", self.bad,
                                    sample.key_expr, error)
                    continue
            samples.append(Sample(topic.suffix, payload, message, time.time_ns()))
        return samples

    def runtime_info(self) -> InfoMsg | None:
        """The runtime's ``info`` reply once one came; until then asked at most every INFO_RETRY_S
        (a query waits up to INFO_TIMEOUT_S for an answer)."""
        if self.info is None and time.monotonic() >= self._next_info:
            self._next_info = time.monotonic() + INFO_RETRY_S
            for reply in self.session.get(f"{self.prefix}/info", timeout=INFO_TIMEOUT_S):
                if reply.ok is not None:
                    try:
                        self.info = decode_info(reply.ok.payload.to_bytes())
                    except MessageError as error:
                        log.warning("dashboard: runtime info unreadable: %s", error)
        return self.info

    def close(self) -> None:
        self.subscriber.undeclare()
        self.session.close()

    def __enter__(self) -> "RuntimeFeed":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

"""The dashboard process: subscribes to the runtime's zenoh topics and serves them to Foxglove or
Lichtblick over the Foxglove WebSocket protocol (``foxglove-sdk``) and to the crew web page.

It runs on the vessel as the optional ``dashboard`` entry of the process table (``[dashboard]
enabled = true``), or anywhere that reaches the runtime's zenoh as
``usv-edge foxglove --connect tcp/HOST:7447``. It only subscribes: perception and the publisher
never wait for it, and when it fails the runtime is "degraded", never blind.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import foxglove
import numpy as np

from edge_runtime.config import DashboardConfig, RuntimeConfig
from edge_runtime.dashboards.crew_page import CrewPageServer, CrewState
from edge_runtime.dashboards.feed import RuntimeFeed, Sample, local_endpoints
from edge_runtime.dashboards.foxglove_view import FoxgloveView, Mounting
from edge_runtime.interfaces.messages import DetectionsMsg, GridMsg, StatusMsg

POLL_S = 0.02
NICENESS = 10  # the views run behind perception when the CPU is short (os.nice: lower priority)

log = logging.getLogger(__name__)


class Dashboard:
    """The Foxglove server and the crew page over one feed; ``step()`` forwards what arrived."""

    def __init__(self, feed: RuntimeFeed, section: DashboardConfig) -> None:
        self.feed = feed
        self.context = foxglove.Context()
        self.view = FoxgloveView(self.context, None)
        self.crew = CrewState()
        self.server = None
        self.page = None
        if section.foxglove_port:
            tls = {}
            if section.tls_cert:
                tls = {"tls_cert": Path(section.tls_cert).read_bytes(), "tls_key": Path(section.tls_key).read_bytes()}
            try:
                self.server = foxglove.start_server(name="usv-edge", host=section.foxglove_host,
                                                    port=section.foxglove_port, context=self.context, **tls)
            except RuntimeError as error:
                raise RuntimeError(f"Foxglove server: cannot listen on {section.foxglove_host}:"
                                   f"{section.foxglove_port}: {error}; change [dashboard] foxglove_port") from None
        if section.web_port:
            try:
                self.page = CrewPageServer(self.crew, section.web_host, section.web_port)
            except RuntimeError:
                self.close()
                raise

    @property
    def foxglove_port(self) -> int | None:
        return None if self.server is None else self.server.port

    def step(self) -> int:
        """Forward every sample that arrived; the number forwarded."""
        if self.view.mounting is None:
            info = self.feed.runtime_info()
            if info is not None:
                self.view.mounting = Mounting.from_camera_section(info.config["camera"])
                self.crew.vessel = info.vessel
        samples = self.feed.drain()
        for sample in samples:
            self.forward(sample)
        return len(samples)

    def forward(self, sample: Sample) -> None:
        message = sample.message
        if isinstance(message, DetectionsMsg):
            self.view.detections(message)
            self.crew.set_detections(message, sample.arrival_ns)
        elif isinstance(message, GridMsg):
            self.view.drivable_grid(message)
            self.crew.set_grid(message)
        elif isinstance(message, StatusMsg):
            self.view.status_message(message, sample.payload)
            self.crew.set_status(message)
        elif sample.suffix == "preview":
            image = cv2.imdecode(np.frombuffer(sample.payload, np.uint8), cv2.IMREAD_GRAYSCALE)
            if image is None:
                log.warning("dashboard: a preview of %d bytes is not a JPEG; skipped", len(sample.payload))
                return
            self.view.camera_image(sample.payload, sample.arrival_ns, image.shape[1])
            self.crew.set_preview(sample.payload)

    def close(self) -> None:
        if self.page is not None:
            self.page.close()
        if self.server is not None:
            self.server.stop()


def serve(connect: Sequence[str], prefix: str, section: DashboardConfig, until: Callable[[], bool],
          on_start: Callable[[Dashboard], None] | None = None, on_step: Callable[[int], None] | None = None) -> None:
    """Run a dashboard until ``until()`` turns true."""
    with RuntimeFeed(connect, prefix) as feed:
        dashboard = Dashboard(feed, section)
        try:
            if on_start is not None:
                on_start(dashboard)
            while not until():
                forwarded = dashboard.step()
                if on_step is not None:
                    on_step(forwarded)
                time.sleep(POLL_S)
        finally:
            dashboard.close()


def main(config: RuntimeConfig, instance: str, name: str) -> None:
    """Process entry (runtime/processes.py, ``dashboard``)."""
    from edge_runtime.runtime.health import HealthReporter
    from edge_runtime.runtime.lifecycle import stop_requested

    os.nice(NICENESS)
    health = HealthReporter(instance, name)

    def started(dashboard: Dashboard) -> None:
        log.info("dashboard: Foxglove on ws://%s:%s, crew page on %s", config.dashboard.foxglove_host,
                 dashboard.foxglove_port, dashboard.page.url if dashboard.page else "(off)")
        health.set_state("ok")

    def stepped(forwarded: int) -> None:
        if forwarded:
            health.tick("messages")
        health.beat()

    try:
        serve(local_endpoints(config.zenoh), config.zenoh.prefix, config.dashboard, stop_requested, started, stepped)
    except Exception as error:
        health.set_state("failed", f"{type(error).__name__}: {error}")
        raise
    finally:
        health.close()

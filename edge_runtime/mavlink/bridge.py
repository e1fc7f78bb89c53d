"""The MAVLink bridge process: the perception ring in, the autopilot's obstacle feed out, the
vessel pose back. Three parts, each its own module, joined here in one loop:

- ``link.Link`` keeps the link open (open, back-off, reopen after silence), sends and receives;
  ``signing.SignatureCheck`` checks incoming signatures when a key is set;
- ``autopilot.AutopilotTracker`` hears the configured autopilot (and reports any other) and keeps
  the vessel pose in the ``vessel`` stream for the publisher;
- ``feed.ObstacleFeed`` reads perception and sends OBSTACLE_DISTANCE, HEARTBEAT and STATUSTEXT on
  schedule, never a frame older than ``stale_ms``, reporting its state with hysteresis (sector
  logic: ``sectors.py``).

Health: degraded while the link is down, the feed is off (no frame yet, or stale), the configured
autopilot is not heard (saying so when what arrives fails the signature check), or another
autopilot was heard recently; the counts are in the counters. The runtime never restarts for any
of it.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from edge_runtime.config import RuntimeConfig
from edge_runtime.mavlink.autopilot import AutopilotTracker
from edge_runtime.mavlink.feed import ObstacleFeed
from edge_runtime.mavlink.link import Link, LinkUrl, parse_link_url
from edge_runtime.mavlink.sectors import SectorLayout
from edge_runtime.mavlink.signing import read_signing_key
from edge_runtime.runtime.health import HealthReporter
from edge_runtime.runtime.lifecycle import stop_requested, wait_for_stop
from edge_runtime.runtime.logs import RateLimitedLog

MAX_WAIT_S = 0.02  # the loop wakes at least this often

log = logging.getLogger(__name__)
limited = RateLimitedLog(log)


@dataclass(frozen=True)
class BridgeSettings:
    """``[mavlink]`` checked and resolved: what the bridge needs and nothing it must re-validate."""

    link: LinkUrl
    source_system: int
    source_component: int
    autopilot: tuple[int, int]  # the system and component id the autopilot is accepted by
    rate_hz: float
    layout: SectorLayout
    stale_ms: float
    signing_key: bytes | None
    obstacle_3d: bool
    simulated: bool  # [mavlink] sim_autopilot: the autopilot heard is the simulated one, and is named so


def settings_from_config(config: RuntimeConfig) -> BridgeSettings:
    """Check the section before anything opens; ValueError naming the file and the field (``usv-edge
    run``'s preflight calls it at start-up, the bridge calls it again)."""
    section = config.mavlink
    hfov = section.hfov_deg or config.camera.hfov_deg
    try:
        layout = SectorLayout(hfov_deg=hfov, yaw_deg=section.yaw_deg, sectors=section.sectors,
                              min_distance_m=section.min_distance_m, max_distance_m=section.max_distance_m)
    except ValueError as error:
        raise ValueError(f"{config.origin}: [mavlink]: {error}") from None
    try:  # both messages name their field (mavlink.url, mavlink.signing_key_file)
        link = parse_link_url(section.url)
        key = read_signing_key(section.signing_key_file) if section.signing_key_file else None
    except ValueError as error:
        raise ValueError(f"{config.origin}: {error}") from None
    return BridgeSettings(link, section.source_system, section.source_component,
                          (section.autopilot_system, section.autopilot_component), section.rate_hz, layout,
                          float(section.stale_ms), key, section.obstacle_3d, section.sim_autopilot)


class Bridge:
    """One bridge: call ``step()`` in a loop (``run()`` does), ``close()`` at the end."""

    def __init__(self, settings: BridgeSettings, instance: str, health: HealthReporter) -> None:
        self.settings = settings
        self.health = health
        self.link = Link(settings.link, settings.source_system, settings.source_component, settings.signing_key,
                         health)
        self.autopilot = AutopilotTracker(*settings.autopilot, instance, health, self.link.send, settings.simulated)
        self.feed = ObstacleFeed(instance, settings.layout, settings.rate_hz, settings.stale_ms,
                                 settings.obstacle_3d, health, self.link.send)
        self._rejected_at = -1.0  # when a packet last failed the signature check

    def run(self) -> None:
        while not stop_requested():
            self.step()

    def step(self) -> None:
        now = time.monotonic()
        if self.link.ensure(now):
            self.autopilot.link_opened(now)
            self.feed.link_opened()
        for message in self.link.receive(now):
            self._handle(message, now)
        if self.autopilot.heard:
            self.link.autopilot_silent(self.autopilot.silent_s(now), now)
        self.feed.step(now)
        self.autopilot.write_pose(now)
        self._report(now)
        self.health.beat()
        self.link.wait(min(self.feed.next_obstacle - time.monotonic(), MAX_WAIT_S))

    def _handle(self, message, now: float) -> None:
        kind = message.get_type()
        if kind == "BAD_DATA":
            if getattr(message, "reason", "") == "Invalid signature":  # wrong key, unsigned or replayed
                self._rejected_at = now
                self.health.count("signature_rejected")
                limited.warning("MAVLink: a packet failed the signature check (wrong key, unsigned or replayed)")
            else:
                self.health.count("bad_packets")
                limited.warning("MAVLink: skipped bad data (%s)", getattr(message, "reason", "?"))
        elif kind == "TIMESYNC":
            self.feed.handle_timesync(message)
        else:
            self.autopilot.handle(message, now)

    def _report(self, now: float) -> None:
        signing = self.link.signing
        if signing is not None:
            self.health.counters["signature_bad"] = signing.bad_signature
            self.health.counters["signature_replayed"] = signing.replayed
        if not self.link.up:
            self.health.set_state("degraded", f"MAVLink link {self.settings.link.device} down")
            return
        problems = [p for p in (self.feed.problem(),
                                self.autopilot.problem(now, self._rejected_at > self.autopilot.heard_at)) if p]
        if problems:
            self.health.set_state("degraded", "; ".join(problems))
        else:
            self.health.set_state("ok", f"autopilot {self.autopilot.name} heard")

    def close(self) -> None:
        self.link.close()
        self.feed.close()
        self.autopilot.close()


def main(config: RuntimeConfig, instance: str, name: str) -> None:
    """The process entry of the table (``edge_runtime.mavlink.bridge:main``)."""
    health = HealthReporter(instance, name)
    try:
        try:
            settings = settings_from_config(config)
        except ValueError as error:  # a bad key file or layout: say so and stay down, never send unsigned
            log.error("MAVLink bridge not started: %s", error)
            health.set_state("failed", str(error))
            while not wait_for_stop(0.2):
                health.beat()
            return
        bridge = Bridge(settings, instance, health)
        try:
            bridge.run()
        finally:
            bridge.close()
    finally:
        health.close()

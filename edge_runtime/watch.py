"""`usv-edge watch [KEY]`: a live plain-text view of a runtime's zenoh streams (rates, the latest
detections, the grid's make-up, health), for a person at a terminal or a quick check over SSH.

It is also the reference reader: everything it shows comes through the typed decoders of
``edge_runtime.interfaces.messages``, exactly as a dashboard would read it.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, TextIO

import zenoh

from edge_runtime import topics
from edge_runtime.cli_support import add_runtime_endpoint_args, runtime_endpoints
from edge_runtime.interfaces.messages import DetectionsMsg, GridMsg, MessageError, StatusMsg, decode_info
from edge_runtime.outputs.zenoh_session import zenoh_config

RATE_WINDOW_S = 2.0
INFO_TIMEOUT_S = 2.0
CLEAR = "\033[H\033[2J"


def register(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "watch",
        help="show a runtime's zenoh streams live: rates, detections, grid, health",
        description="Connect to a running usv-edge over zenoh and print, every --interval seconds,\n"
        "each key's rate and the latest detections, drivable grid and status.\n\n"
        "KEY narrows the view: a topic name (detections, drivable_grid, preview, status)\n"
        "or a full key expression. The default prefix usv/*/perception sees every vessel;\n"
        "the runtime listens on tcp/127.0.0.1:7447 by default ([zenoh] listen).",
        epilog="examples:\n  usv-edge watch\n  usv-edge watch detections --connect tcp/10.0.0.5:7447\n"
        "  usv-edge watch 'usv/vessel-1/perception/**' --duration 10",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("key", nargs="?", default="**", metavar="KEY",
                        help="topic name or key expression (default: every key under --prefix)")
    add_runtime_endpoint_args(parser)
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="stop after S seconds (default: run until Ctrl-C); exit 1 if nothing arrived")
    parser.add_argument("--interval", type=float, default=1.0, metavar="S", help="seconds between refreshes")
    parser.set_defaults(handler=run)


def key_expression(key: str, prefix: str) -> str:
    """A topic name becomes ``<prefix>/<name>``; anything with a slash is taken as it is."""
    if "/" in key:
        return key
    if key != "**" and key not in topics.TOPIC_BY_SUFFIX:
        raise ValueError(f"KEY {key!r} is neither a topic ({', '.join(topics.TOPIC_BY_SUFFIX)}) nor a key expression")
    return f"{prefix}/{key}"


@dataclass
class KeyStats:
    """What arrived on one key."""

    count: int = 0
    bad: int = 0
    last_bytes: int = 0
    last_mono: float = 0.0
    error: str = ""
    arrivals: deque = field(default_factory=deque)
    latest: Any = None

    def rate(self, now: float) -> float:
        while self.arrivals and now - self.arrivals[0] > RATE_WINDOW_S:
            self.arrivals.popleft()
        return len(self.arrivals) / RATE_WINDOW_S


class Watch:
    """Sample bookkeeping and the text view; separate from zenoh so the view is easy to test."""

    def __init__(self) -> None:
        self.keys: dict[str, KeyStats] = {}
        self.alive: dict[str, bool] = {}
        self.info_line = ""

    def receive(self, key: str, payload: bytes, now: float) -> None:
        stats = self.keys.setdefault(key, KeyStats())
        stats.count += 1
        stats.last_bytes, stats.last_mono = len(payload), now
        stats.arrivals.append(now)
        topic = topics.topic_of(key)
        if topic is None or topic.decode is None:
            return
        try:
            stats.latest = topic.decode(payload)
        except MessageError as error:
            stats.bad += 1
            stats.error = str(error)

    def render(self, now: float, header: str) -> str:
        lines = [header]
        if self.info_line:
            lines.append(self.info_line)
        for token, present in sorted(self.alive.items()):
            lines.append(f"alive: {token} {'present' if present else 'GONE'}")
        if not self.keys:
            lines.append("nothing received yet (is the runtime running, and is --connect its listen endpoint?)")
        else:
            lines.append(f"{'KEY':<48} {'RATE Hz':>8} {'COUNT':>7} {'AGE s':>6} {'BYTES':>8} {'BAD':>4}")
            for key, stats in sorted(self.keys.items()):
                lines.append(f"{key:<48} {stats.rate(now):>8.1f} {stats.count:>7} {now - stats.last_mono:>6.2f} "
                             f"{stats.last_bytes:>8} {stats.bad:>4}")
                if stats.error:
                    lines.append(f"  last error: {stats.error}")
        for stats in self.keys.values():
            if isinstance(stats.latest, DetectionsMsg):
                lines.extend(_detections_lines(stats.latest))
            elif isinstance(stats.latest, GridMsg):
                counts = stats.latest.counts()
                lines.append(f"grid seq {stats.latest.seq}: {stats.latest.rows}x{stats.latest.cols} cells of "
                             f"{stats.latest.cell_m:g} m: free {counts['free']}, occupied {counts['occupied']}, "
                             f"unknown {counts['unknown']}")
            elif isinstance(stats.latest, StatusMsg):
                lines.extend(_status_lines(stats.latest))
        return "\n".join(lines)


def _detections_lines(msg: DetectionsMsg) -> list[str]:
    total = msg.latency_ms.get("total")
    head = (f"detections seq {msg.seq}: camera frame {msg.camera_seq}, radar frames {msg.radar_seqs or 'none'}, "
            f"latency {total:.0f} ms" if total is not None else f"detections seq {msg.seq}")
    count = len(msg.detections)
    head += f": {count} detection{'' if count == 1 else 's'}"  # never a blank: none found is said
    lines = [head + (f"  DEGRADED: {', '.join(msg.degraded)}" if msg.degraded else "")]
    for det in msg.detections[:12]:
        where = (f"{det.range_m:6.1f} m {det.bearing_deg:+6.1f} deg" if det.range_m is not None else "   no range      ")
        speed = f" {det.radial_velocity_mps:+.1f} m/s" if det.radial_velocity_mps is not None else ""
        lines.append(f"  {det.class_name:<7} {det.score:.2f} {where} {det.range_source}"
                     + (f" ({det.radar_points} returns)" if det.radar_points else "") + speed)
    if len(msg.detections) > 12:
        lines.append(f"  ... and {len(msg.detections) - 12} more")
    return lines


def _status_lines(msg: StatusMsg) -> list[str]:
    lines = [f"status of {msg.vessel}: {msg.health.upper()}" + (f": {'; '.join(msg.degraded)}" if msg.degraded else "")]
    for name, comp in sorted(msg.components.items()):
        parts = [f"{k} {v:.1f} Hz" for k, v in comp.rates_hz.items()]
        slowest = max(comp.latency_ms.items(), key=lambda kv: kv[1].get("p50", 0.0), default=None)
        if slowest is not None:
            parts.append(f"{slowest[0]} p50 {slowest[1].get('p50', 0):.0f} ms")
        if comp.cpu_percent is not None:
            parts.append(f"cpu {comp.cpu_percent:.0f}%")
        if comp.rss_mb is not None:
            parts.append(f"{comp.rss_mb:.0f} MB")
        lines.append(f"  {name:<11} {comp.state:<9} {', '.join(parts)}" + (f"  ({comp.reason})" if comp.reason else ""))
    for title, gaps in (("skipped (by design)", msg.skipped), ("lost", msg.lost)):
        if gaps:
            lines.append(f"  {title}: " + ", ".join(f"{k} {v}" for k, v in gaps.items()))
    return lines


def _info_line(session: zenoh.Session, prefix: str) -> str:
    for reply in session.get(f"{prefix}/info", timeout=INFO_TIMEOUT_S):
        if reply.ok is None:
            continue
        try:
            info = decode_info(reply.ok.payload.to_bytes())
        except MessageError as error:
            return f"runtime info unreadable: {error}"
        model = info.model
        name = f"{model.get('model_name')} {model.get('model_version')}" if "model_name" in model else model.get("error")
        return f"runtime: usv-edge {info.version} on vessel {info.vessel}, model {name}"
    return "runtime info: no answer to the info query"


def run(args: argparse.Namespace) -> int:
    return watch(args.key, runtime_endpoints(args), args.prefix, args.duration, args.interval,
                 sys.stdout)


def watch(key: str, connect: list[str], prefix: str, duration: float | None, interval: float, out: TextIO) -> int:
    if duration is not None and duration <= 0 or interval <= 0:
        print("usv-edge watch: --duration and --interval must be positive seconds", file=sys.stderr)
        return 2
    try:
        expression = key_expression(key, prefix)
    except ValueError as error:
        print(f"usv-edge watch: {error}", file=sys.stderr)
        return 2
    view = Watch()
    clear = out.isatty()
    try:
        session = zenoh.open(zenoh_config("client", connect=connect))
    except zenoh.ZError as error:
        print(f"usv-edge watch: cannot reach {', '.join(connect)}: {error}; is the runtime running and listening "
              f"there ([zenoh] listen)?", file=sys.stderr)
        return 1
    with session:
        subscriber = session.declare_subscriber(expression, zenoh.handlers.RingChannel(256))
        alive = session.liveliness().declare_subscriber(f"{prefix}/alive", zenoh.handlers.RingChannel(16), history=True)
        view.info_line = _info_line(session, prefix)
        start = time.monotonic()
        next_render = start
        try:
            while duration is None or time.monotonic() - start < duration:
                while (sample := subscriber.try_recv()) is not None:
                    view.receive(str(sample.key_expr), sample.payload.to_bytes(), time.monotonic())
                while (token := alive.try_recv()) is not None:
                    view.alive[str(token.key_expr)] = token.kind == zenoh.SampleKind.PUT
                now = time.monotonic()
                if now >= next_render:
                    header = f"usv-edge watch {expression} via {', '.join(connect)}  t={now - start:.1f} s"
                    print((CLEAR if clear else "") + view.render(now, header) + ("" if clear else "\n"), file=out,
                          flush=True)
                    next_render = now + interval
                time.sleep(0.01)
        except KeyboardInterrupt:
            return 0
        finally:
            alive.undeclare()
            subscriber.undeclare()
    if not view.keys:
        print(f"usv-edge watch: nothing arrived on {expression} in {duration:g} s", file=sys.stderr)
        return 1
    return 0

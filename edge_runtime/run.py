"""`usv-edge run`: the main job. Load and check the configuration and the model, then supervise one
OS process per component (process table: edge_runtime/runtime/processes.py) until SIGINT or
SIGTERM, printing one status line a second."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from edge_runtime.config import ConfigError, RuntimeConfig, load_config

if TYPE_CHECKING:  # imported lazily at run time: `usv-edge --help` stays fast
    from edge_runtime.interfaces.health import HealthRecord
    from edge_runtime.runtime.supervisor import Supervisor

log = logging.getLogger("usv-edge")

HEALTH_ORDER = ("ok", "starting", "degraded", "failed")


def register(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "run",
        help="run the perception runtime (embedded default: the synthetic world with the bundled model)",
        description="""\
Run the perception runtime: camera and radar drivers, ASY-VRNet perception,
the zenoh publisher and the MAVLink bridge, each its own OS process, frames
passed through shared memory, crashed processes restarted with back-off.

Without --config the embedded default runs: the live synthetic world (camera
30 Hz, radar 15 Hz), the bundled model, zenoh in peer mode listening on
tcp/127.0.0.1:7447 (no multicast), MAVLink OBSTACLE_DISTANCE to
udpout:127.0.0.1:14550, where a simulated autopilot answers ([mavlink]
sim_autopilot; a file that sets mavlink.url has none unless it asks for it).
A file given with --config states only what differs
(deploy/config/usv-edge.example.toml documents every key).

Before anything starts, the configuration, the model (loads, metadata
complete) and the files the drivers need are checked; any problem stops here
with a message naming the file and the field. Once running, one line a
second shows rates, latency and health; Ctrl-C or SIGTERM stops everything
within 5 s.""",
        epilog="""\
exit status: 0 stopped on request (or --duration), 2 configuration or model unusable.

examples:
  usv-edge run --model model.onnx
  usv-edge run --config /etc/usv-edge/usv-edge.toml
  usv-edge run --model model.onnx --duration 30      # a timed run, e.g. in CI""",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--config", type=Path, metavar="FILE", help="TOML configuration (default: the embedded one)")
    parser.add_argument("--model", type=Path, metavar="PATH",
                        help="ONNX model from `usv-train export` (overrides [perception] model)")
    parser.add_argument("--duration", type=positive_seconds, metavar="S", help="stop after S seconds (default: run "
                        "until Ctrl-C / SIGTERM)")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                        help="log level of every process (default INFO; logs go to stderr)")
    parser.add_argument("--quiet", action="store_true", help="no status line on stdout")
    parser.set_defaults(handler=run)


def positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"--duration must be positive, got {text}")
    return value


def configured(config_path: Path | None, model: Path | None) -> RuntimeConfig:
    """The configuration of the file (or the default) with ``--model`` applied."""
    config = load_config(config_path)
    if model is not None:
        config = dataclasses.replace(config, perception=dataclasses.replace(config.perception,
                                                                            model=str(model.resolve())))
    return config


def run(args: argparse.Namespace) -> int:
    from edge_runtime.runtime.preflight import StartupError, preflight
    from edge_runtime.runtime.logs import install_flood_filter
    from edge_runtime.runtime.supervisor import LOG_FORMAT, Supervisor, default_instance

    logging.basicConfig(level=args.log_level, format=LOG_FORMAT, stream=sys.stderr)
    install_flood_filter()
    try:
        config = configured(args.config, args.model)
        metadata = preflight(config, model_from_option=args.model is not None)
    except (ConfigError, StartupError) as error:
        print(f"usv-edge run: {error}", file=sys.stderr)
        return 2
    instance = default_instance(config)
    log.info("model %s %s (%s), input %dx%d; runtime instance %s", metadata.model_name, metadata.model_version,
             metadata.precision, *metadata.input_size, instance)
    supervisor = Supervisor(config, instance, log_level=logging.getLevelName(args.log_level))
    seconds = [0]

    def print_status(supervisor: Supervisor) -> None:
        seconds[0] += 1
        print(status_line(supervisor, seconds[0]), flush=True)

    why = supervisor.run(args.duration, None if args.quiet else print_status)
    log.info("stopped: %s", why)
    return 0


def status_line(supervisor: Supervisor, elapsed_s: int) -> str:
    """``12 s | ok | camera 30.0 Hz radar 15.0 Hz | perception 9.7 Hz 41/58 ms | skipped 612 lost 0 | restarts 0``:
    skipped are camera frames perception passed over by design (it takes the newest), lost are
    frames that should have arrived and did not (``frame_gaps``)."""
    from edge_runtime.interfaces.messages import frame_gaps
    from edge_runtime.runtime.health import read_health, with_process_table

    names = list(supervisor.children)
    health = with_process_table(read_health(supervisor.instance, names, supervisor.config.supervisor),
                                supervisor.processes())
    rates: dict[str, float] = {}
    for record in health.values():
        if record is not None:
            for stream in ("camera", "radar"):
                rates[stream] = rates.get(stream, 0.0) + record.rates_hz.get(stream, 0.0)
    parts = [f"{elapsed_s:4d} s", overall(health, supervisor)]
    parts.append(" ".join(f"{stream} {rate:.1f} Hz" for stream, rate in rates.items()) or "no sensors")
    perception = health.get("perception")
    if perception is not None:
        total = perception.latency_ms.get("total")
        latency = f" {total['p50']:.0f}/{total['p99']:.0f} ms p50/p99" if total else ""
        parts.append(f"perception {perception.rates_hz.get('frames', 0.0):.1f} Hz{latency}")
    restarts = sum(c.restarts for c in supervisor.children.values())
    skipped, lost = frame_gaps({name: record.counters for name, record in health.items() if record is not None})
    parts += [f"skipped {sum(skipped.values())} lost {sum(lost.values())}", f"restarts {restarts}"]
    return " | ".join(parts)


def overall(health: dict[str, HealthRecord | None], supervisor: Supervisor) -> str:
    """The worst state of any process (a critical one not reporting = failed), with who is at fault."""
    worst, blamed = "ok", []
    for name, record in health.items():
        state = record.state if record is not None else "starting"
        if state == "failed" and not supervisor.children[name].spec.critical:
            state = "degraded"  # the runtime still perceives without it
        if HEALTH_ORDER.index(state) > HEALTH_ORDER.index(worst):
            worst, blamed = state, []
        if state == worst and state != "ok":
            blamed.append(f"{name}: {record.reason}" if record is not None and record.reason else name)
    return worst + (f" ({'; '.join(blamed)})" if blamed else "")

"""`usv-edge bench pipeline`: the whole runtime, measured from outside as a consumer sees it.

The real processes run (supervisor, drivers, perception, publisher, bridge); a zenoh subscriber
in this process receives the detections and compares each message's capture stamp with its
arrival (CLOCK_MONOTONIC is system-wide, so the difference is capture-to-publication latency).
Each message also carries its own stage times, so the latency splits into capture to perceived
(the frame's wait in the camera ring plus perception's stages) and perceived to arrival (publisher
and zenoh), and the inference p50 of the target is over exactly the messages measured.
CPU and RSS per process come from /proc/<pid>/stat and /proc/<pid>/statm (no psutil on the
vessel). Reported against the targets: p50 <= inference p50 + 30 ms, p99 <= 2 x p50, everything
outside inference <= 20 % of one core, RSS growth <= 5 % over the run.

"Outside inference" is the CPU of publisher, bridge and real sensor drivers (measured from /proc)
plus perception's own stages other than inference, estimated as frames/s x the sum of their p50
wall times (for single-threaded Python stages wall time bounds CPU time from above). Perception's
process CPU cannot be split from /proc alone: on a loaded machine inference wall time includes
waiting for a core, so "process CPU minus inference time" would understate the rest. The ``sim``
and ``replay`` drivers stand in for the sensors (rendering a world, decoding JPEGs) and are
reported apart, not counted against the budget.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import socket
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from edge_runtime.config import COMBINED_DRIVERS, RuntimeConfig

if TYPE_CHECKING:  # type hints only: the runtime is imported lazily, in measure()
    from edge_runtime.interfaces.health import HealthRecord

SENSOR_STAND_INS = ("sensors",)  # sim/replay: the synthetic or recorded world, not a device driver
FIRST_OUTPUT_TIMEOUT_S = 120.0

log = logging.getLogger(__name__)


def register(bench_commands: argparse._SubParsersAction) -> None:
    parser = bench_commands.add_parser(
        "pipeline",
        help="end-to-end latency, frame rate, drops, CPU and memory of the running pipeline",
        description=__doc__.split("\n\n", 1)[1],
        epilog="example:  usv-edge bench pipeline --model model.onnx --duration 30 --json",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--duration", type=float, default=20.0, metavar="S",
                        help="seconds measured after the first detections arrive (default 20)")
    parser.add_argument("--config", type=Path, metavar="FILE", help="TOML configuration (default: the embedded one)")
    parser.add_argument("--model", type=Path, metavar="PATH", help="ONNX model (overrides [perception] model)")
    parser.add_argument("--keep-endpoints", action="store_true",
                        help="use the configured zenoh endpoints (default: a free loopback port, so the bench "
                             "never meets another runtime)")
    parser.add_argument("--views", action="store_true",
                        help="measure with [dashboard] and [recorder] off and on, side by side (bench/views.py)")
    parser.add_argument("--rounds", type=int, default=1, metavar="N", help="with --views: off/on rounds (default 1)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(handler=run)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def isolated(config: RuntimeConfig) -> RuntimeConfig:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    return dataclasses.replace(config, zenoh=dataclasses.replace(
        config.zenoh, mode="peer", listen=(endpoint,), connect=(), multicast_scouting=False))


class Arrivals:
    """Detections messages received by the subscriber (on zenoh's thread): arrival vs capture."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.latency_ms: list[float] = []
        self.perceived_ms: list[float] = []  # capture to perception done: each message's own ``total`` stage
        self.inference_ms: list[float] = []  # each measured message's own inference time
        self.other_stages_ms: list[float] = []  # its perception stages besides inference, summed
        self.seqs: list[int] = []
        self.bad = 0
        self.measuring = False
        self.first = threading.Event()

    def on_sample(self, sample: Any) -> None:
        from edge_runtime.interfaces.messages import MessageError, decode_detections

        arrived = time.monotonic_ns()
        try:
            message = decode_detections(bytes(sample.payload))
        except MessageError:
            self.bad += 1
            return
        self.first.set()
        if message.camera_seq < 0:
            return  # a radar-only message (camera lost) has no camera capture to measure from
        with self.lock:
            if self.measuring:
                latency_ms = (arrived - message.stamp.mono_ns) / 1e6
                self.latency_ms.append(latency_ms)
                self.perceived_ms.append(message.latency_ms.get("total", math.nan))
                self.inference_ms.append(message.latency_ms.get("inference", math.nan))
                self.other_stages_ms.append(sum(ms for stage, ms in message.latency_ms.items()
                                                if stage not in ("inference", "total")))
                self.seqs.append(message.seq)


def measure(config: RuntimeConfig, duration_s: float, progress: bool = True,
            model_from_option: bool = False) -> dict[str, Any]:
    """Run the runtime, measure it for ``duration_s`` once it produces output, stop it."""
    from edge_runtime.outputs.zenoh_session import zenoh_config
    from edge_runtime.runtime.health import CpuMeter, proc_rss_mb, read_health
    from edge_runtime.runtime.preflight import preflight
    from edge_runtime.runtime.supervisor import Supervisor, default_instance
    from edge_runtime.topics import key

    import zenoh

    metadata = preflight(config, model_from_option)
    instance = default_instance(config) + "_bench"
    supervisor = Supervisor(config, instance)
    arrivals = Arrivals()
    session = zenoh.open(zenoh_config("peer", (), config.zenoh.listen, False))
    subscriber = session.declare_subscriber(key(config.zenoh.prefix, "detections"), arrivals.on_sample)
    try:
        supervisor.start()
        deadline = time.monotonic() + FIRST_OUTPUT_TIMEOUT_S
        while not arrivals.first.is_set():
            supervisor.poll()
            if time.monotonic() > deadline:
                raise RuntimeError(f"no detections within {FIRST_OUTPUT_TIMEOUT_S:g} s; processes: "
                                   f"{supervisor.processes()}")
            time.sleep(0.05)
        time.sleep(1.0)  # let the first, slow frames (session warm-up) pass
        pids = {name: info["pid"] for name, info in supervisor.processes().items() if info["pid"]}
        meters = {name: CpuMeter(pid, span_s=0.0) for name, pid in pids.items()}
        rss_start = {name: proc_rss_mb(pid) for name, pid in pids.items()}
        health_start = read_health(instance, list(pids))
        with arrivals.lock:
            arrivals.measuring = True
        started = time.monotonic()
        for _ in tqdm(range(int(duration_s * 10)), desc="measuring", unit="0.1 s", disable=not progress,
                      file=sys.stderr, leave=False):
            supervisor.poll()
            time.sleep(max(0.0, started + (_ + 1) / 10 - time.monotonic()))
        with arrivals.lock:
            arrivals.measuring = False
        elapsed = time.monotonic() - started
        cpu = {name: meter.percent() for name, meter in meters.items()}
        rss_end = {name: proc_rss_mb(pid) for name, pid in pids.items()}
        health_end = read_health(instance, list(pids))
        restarts = {name: info["restarts"] for name, info in supervisor.processes().items()}
    finally:
        subscriber.undeclare()
        session.close()
        supervisor.stop()
    return summarise(config, metadata, arrivals, elapsed, cpu, rss_start, rss_end, health_start, health_end,
                     restarts)


def _counter_delta(start: dict[str, HealthRecord | None], end: dict[str, HealthRecord | None], name: str,
                   prefix: str) -> int:
    def total(records: dict[str, HealthRecord | None]) -> int:
        record = records.get(name)
        return sum(v for k, v in record.counters.items() if k.startswith(prefix)) if record is not None else 0

    return total(end) - total(start)


def summarise(config: RuntimeConfig, metadata: Any, arrivals: Arrivals, elapsed: float, cpu: dict,
              rss_start: dict, rss_end: dict, health_start: dict[str, HealthRecord | None],
              health_end: dict[str, HealthRecord | None], restarts: dict) -> dict:
    latency = np.array(arrivals.latency_ms)
    seqs = np.array(arrivals.seqs)
    received = len(latency)
    missed_messages = int(np.sum(np.diff(seqs) - 1)) if received > 1 else 0
    perception = health_end.get("perception")
    perception_stages_ms = perception.latency_ms if perception is not None else {}
    inference = np.array(arrivals.inference_ms)
    perceived = np.array(arrivals.perceived_ms)
    inference_p50 = _median(inference)  # over the same messages as the latency
    fps = received / elapsed if elapsed > 0 else 0.0
    p50, p99 = _percentile(latency, 50), _percentile(latency, 99)
    processes = {
        name: {
            "cpu_percent": None if cpu.get(name) is None else round(cpu[name], 1),
            "rss_mb_start": None if rss_start.get(name) is None else round(rss_start[name], 1),
            "rss_mb_end": None if rss_end.get(name) is None else round(rss_end[name], 1),
            "restarts": restarts.get(name, 0),
        }
        for name in cpu
    }
    stand_ins = SENSOR_STAND_INS if config.camera.driver in COMBINED_DRIVERS else ()
    others = [n for n in cpu if n not in stand_ins and n != "perception"]
    others_cpu = sum(cpu[n] or 0.0 for n in others)
    # one thread runs the stages besides inference: their CPU is their mean time times the rate
    other_stages_ms = np.array(arrivals.other_stages_ms)
    perception_rest_cpu = fps * float(other_stages_ms.mean()) / 1000 * 100 if received else 0.0
    outside = others_cpu + perception_rest_cpu
    rss0 = sum(v for v in rss_start.values() if v)
    rss1 = sum(v for v in rss_end.values() if v)
    growth = 100.0 * (rss1 - rss0) / rss0 if rss0 else None
    drops = {
        "camera_frames_perception_skipped": _counter_delta(health_start, health_end, "perception", "skipped_camera"),
        "perception_frames_publisher_missed": _counter_delta(health_start, health_end, "publisher", "dropped"),
        "detections_messages_missed": missed_messages,
    }
    targets = {
        "p50_within_inference_plus_30ms": None if p50 is None or inference_p50 is None else p50 <= inference_p50 + 30,
        "p99_within_2x_p50": None if p50 is None else p99 <= 2 * p50,
        "outside_inference_within_20pct_core": outside <= 20.0,
        "rss_growth_within_5pct": None if growth is None else growth <= 5.0,
    }
    return {
        "benchmark": "pipeline",
        "model": {"name": metadata.model_name, "version": metadata.model_version, "precision": metadata.precision,
                  "input_size": list(metadata.input_size), "path": str(config.model_path())},
        "config": config.origin,
        "drivers": {"camera": config.camera.driver, "radar": config.radar.driver},
        "camera": {"width": config.camera.width, "height": config.camera.height},
        "duration_s": round(elapsed, 2),
        "messages": received,
        "frames_per_s": round(fps, 2),
        "latency_ms": {"p50": _round(p50), "p99": _round(p99), "max": _round(float(latency.max()) if received else None),
                       "inference_p50": _round(inference_p50),
                       # what a tail is made of: the model's own time, or everything around it
                       "inference_p99": _round(_percentile(inference, 99)),
                       "outside_inference_p99": _round(_percentile(latency - inference, 99)),
                       "capture_to_perceived_p50": _round(_median(perceived)),
                       "perceived_to_arrival_p50": _round(_median(latency - perceived)),
                       "stages_p50": {
                           stage: values["p50"] for stage, values in perception_stages_ms.items()}},
        "drops": drops,
        "processes": processes,
        "cpu_percent": {"processes_besides_perception_and_stand_ins": round(others_cpu, 1),
                        "perception_stages_besides_inference_estimate": round(perception_rest_cpu, 1),
                        "outside_inference_estimate": round(outside, 1),
                        "sensor_stand_ins": {n: cpu[n] and round(cpu[n], 1) for n in stand_ins if n in cpu}},
        "rss_growth_percent": _round(growth),
        "targets": targets,
        "bad_messages": arrivals.bad,
    }


def _median(values: np.ndarray) -> float | None:
    return _percentile(values, 50)


def _percentile(values: np.ndarray, q: float) -> float | None:
    values = values[np.isfinite(values)]
    return float(np.percentile(values, q)) if len(values) else None


def _round(value: float | None) -> float | None:
    return None if value is None else round(value, 2)


def run(args: argparse.Namespace) -> int:
    from edge_runtime.config import ConfigError
    from edge_runtime.run import configured
    from edge_runtime.runtime.preflight import StartupError
    from edge_runtime.runtime.supervisor import LOG_FORMAT

    logging.basicConfig(level=logging.WARNING, format=LOG_FORMAT, stream=sys.stderr)
    if not args.duration > 0:
        print(f"usv-edge bench pipeline: --duration must be positive, got {args.duration}", file=sys.stderr)
        return 2
    try:
        config = configured(args.config, args.model)
        if args.views:
            from edge_runtime.bench.views import compare_views, print_views

            result = compare_views(config if args.keep_endpoints else isolated(config), args.duration,
                                   max(1, args.rounds), not args.json, args.model is not None)
            if args.json:
                print(json.dumps(result, indent=2))
            else:
                print_views(result)
            return 0
        result = measure(config if args.keep_endpoints else isolated(config), args.duration, progress=not args.json,
                         model_from_option=args.model is not None)
    except (ConfigError, StartupError) as error:
        print(f"usv-edge bench pipeline: {error}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        latency = result["latency_ms"]
        print(f"{result['frames_per_s']} frames/s, capture to zenoh p50 {latency['p50']} ms p99 {latency['p99']} ms "
              f"(inference p50 {latency['inference_p50']} ms p99 {latency['inference_p99']} ms, the rest p99 "
              f"{latency['outside_inference_p99']} ms), drops {result['drops']}")
        for name, info in result["processes"].items():
            print(f"  {name:<11} cpu {info['cpu_percent']}%  rss {info['rss_mb_start']} -> {info['rss_mb_end']} MB")
        print(f"outside inference ~ {result['cpu_percent']['outside_inference_estimate']}% of a core; "
              f"rss growth {result['rss_growth_percent']}%")
        print("targets: " + ", ".join(f"{k} {'PASS' if v else 'n/a' if v is None else 'FAIL'}"
                                      for k, v in result["targets"].items()))
    return 0

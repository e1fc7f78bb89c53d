"""`usv-edge record` and `usv-edge replay`: keep a voyage, and run it again through the pipeline.
The work is in recorder.py and replay.py, imported when a command runs (`usv-edge --help` stays fast)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path

from edge_runtime.cli_support import add_runtime_endpoint_args, runtime_endpoints


def register(commands: argparse._SubParsersAction) -> None:
    record = commands.add_parser(
        "record",
        help="record a running runtime into rotating MCAP files (outputs, camera JPEGs, radar points)",
        description="Record a running usv-edge on this computer: its zenoh outputs (detections, grid,\n"
        "status, pose) and, from its shared-memory rings, the raw camera frames (JPEG) and radar\n"
        "point sets, into rotating MCAP files that Foxglove and Lichtblick open and that\n"
        "`usv-edge replay` plays through the pipeline again. Without a runtime's rings on this\n"
        "computer (a shore machine) only the outputs are recorded.\n"
        "The [recorder] section of --config (or the embedded default) sets rotation and budget;\n"
        "on the vessel the same runs as the runtime's `recorder` process ([recorder] enabled = true).",
        epilog="examples:\n  usv-edge record --duration 60 --out recordings/\n"
        "  usv-edge record --connect tcp/10.0.0.5:7447 --instance usv1_4242 --camera-hz 10",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    record.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder of the recording's files")
    record.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    add_runtime_endpoint_args(record)
    record.add_argument("--instance", metavar="NAME",
                        help="runtime instance whose camera and radar rings to read (default: the one running "
                             "here, if there is exactly one)")
    record.add_argument("--config", type=Path, metavar="FILE", help="TOML whose [recorder] section to use")
    record.add_argument("--camera-hz", type=float, metavar="HZ", help="camera JPEGs per second (overrides the config)")
    record.set_defaults(handler=run_record)

    replay = commands.add_parser(
        "replay",
        help="run a recording through the pipeline again and say how the outputs differ",
        description="Play a recording's camera frames and radar points through the runtime (camera.driver\n"
        "= \"mcap\"), with the bundled model or --model, and compare what comes out with what was\n"
        "recorded, frame by frame: detections matched by class and IoU, drivable-grid cells that\n"
        "changed, and the latency of both.",
        epilog="examples:\n  usv-edge replay recordings/usv1-20260101T120000Z-0000.mcap\n"
        "  usv-edge replay recordings/ --model new.onnx --json",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    replay.add_argument("path", type=Path, metavar="FILE.mcap", help="a recording file, or a folder of them")
    replay.add_argument("--model", type=Path, metavar="PATH", help="ONNX model (default: the configured one)")
    replay.add_argument("--config", type=Path, metavar="FILE", help="TOML configuration (default: the embedded one)")
    replay.add_argument("--rate", type=float, default=0.0, metavar="HZ",
                        help="camera frames per second (default 0: at the recorded times)")
    replay.add_argument("--speed", type=float, default=1.0, help="recorded time runs this many times faster")
    replay.add_argument("--iou", type=float, default=0.5, help="IoU that makes two boxes one object (default 0.5)")
    replay.add_argument("--json", action="store_true", help="print one JSON object")
    replay.set_defaults(handler=run_replay)


def running_instances() -> list[str]:
    """Instances with a camera ring in /dev/shm whose owner is alive (the runtimes on this computer)."""
    from edge_runtime.runtime.shm import OWNED_INSTANCE, SHM_DIR, pid_alive

    live = []
    for ring in SHM_DIR.glob("usv-*-camera"):
        owner = OWNED_INSTANCE.match(ring.name)
        if owner is None or pid_alive(int(owner["pid"])):
            live.append(ring.name[len("usv-"):-len("-camera")])
    return sorted(live)


def run_record(args: argparse.Namespace) -> int:
    from edge_runtime.config import ConfigError, load_config
    from edge_runtime.recording.recorder import record

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s", stream=sys.stderr)
    try:
        config = load_config(args.config)
    except ConfigError as error:
        print(f"usv-edge record: {error}", file=sys.stderr)
        return 2
    section = dataclasses.replace(config.recorder, out=str(args.out))
    if args.camera_hz is not None:
        section = dataclasses.replace(section, camera_hz=args.camera_hz)
    instance = args.instance
    if instance is None:
        found = running_instances()
        if len(found) > 1:
            print(f"usv-edge record: several runtimes run here ({', '.join(found)}); name one with --instance",
                  file=sys.stderr)
            return 2
        instance = found[0] if found else None
    if instance is None:
        print("usv-edge record: no runtime's camera ring on this computer: recording the zenoh outputs only",
              file=sys.stderr)
    end = None if args.duration is None else time.monotonic() + args.duration
    try:
        recorder = record(runtime_endpoints(args), args.prefix, section, config.vessel.name, instance,
                          None, lambda: end is not None and time.monotonic() >= end)
    except (RuntimeError, ValueError) as error:
        print(f"usv-edge record: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0
    counts = recorder.counts
    print(f"recorded {counts['outputs']} output messages, {counts['camera_frames']} camera frames, "
          f"{counts['radar_frames']} radar frames into {args.out} ({recorder.files.files_opened} files)"
          + (f"; problem: {recorder.files.problem}" if recorder.files.problem else ""))
    return 1 if counts["outputs"] == 0 else 0


def run_replay(args: argparse.Namespace) -> int:
    from edge_runtime.config import ConfigError
    from edge_runtime.recording.reader import RecordingError
    from edge_runtime.recording.replay import print_report, replay
    from edge_runtime.runtime.preflight import StartupError

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(message)s", stream=sys.stderr)
    if not (args.rate >= 0 and args.speed > 0 and 0 < args.iou <= 1):
        print("usv-edge replay: --rate must be >= 0, --speed > 0 and --iou in (0, 1]", file=sys.stderr)
        return 2
    try:
        report = replay(args.path, args.config, args.model, args.rate, args.speed, args.iou)
    except (ConfigError, StartupError, RecordingError) as error:
        print(f"usv-edge replay: {error}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print_report(report)
    return 0 if report["frames"]["compared"] else 1

"""`usv-edge run`: the main job.

Until the multi-process runtime exists, the embedded default drives the synthetic sensor world for a
few seconds and reports what the two sensors delivered, so that `make run` shows the sensor side
working end to end on a fresh machine.
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np

from edge_runtime.cli_support import parse_wh
from edge_runtime.waterscenes.schema import DETECTION_CLASSES


def register(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "run",
        help="run the main job (embedded default: a live synthetic camera + radar sequence)",
        description="Run the perception job. With no configuration it drives the synthetic sensor "
        "world (camera at 30 Hz, radar at 15 Hz) for --duration seconds and prints one line per "
        "second of sensor time and a summary of what arrived.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--duration", type=float, default=3.0, help="seconds of sensor time to run")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic world")
    parser.add_argument("--size", type=parse_wh, default="640x360", help="camera image size WxH")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from edge_runtime.synth.world import SynthConfig, SyntheticWorld

    if args.duration <= 0:
        raise SystemExit(f"--duration must be positive, got {args.duration}")
    width, height = args.size
    world = SyntheticWorld(SynthConfig(width=width, height=height, seed=args.seed))
    frames = Counter()
    radar_points: list[int] = []
    objects = Counter()
    next_report = 1.0
    start = None
    for event in world.sequence(args.duration):
        start = event.timestamp if start is None else start
        frames[event.kind] += 1
        if event.kind == "radar" and event.radar is not None:
            radar_points.append(len(event.radar))
        if event.kind == "camera" and event.sample is not None:
            objects.update(DETECTION_CLASSES[c] for c in event.sample.boxes.classes)
        if event.timestamp - start >= next_report:
            print(
                f"t={event.timestamp - start:5.2f}s camera frames={frames['camera']} radar frames="
                f"{frames['radar']} radar points/frame={np.mean(radar_points) if radar_points else 0:.0f}",
                flush=True,
            )
            next_report += 1.0
    elapsed = args.duration
    print(
        f"summary: {frames['camera']} camera frames ({frames['camera'] / elapsed:.1f} Hz), "
        f"{frames['radar']} radar frames ({frames['radar'] / elapsed:.1f} Hz), "
        f"radar points/frame min/median/max = "
        + (f"{min(radar_points)}/{int(np.median(radar_points))}/{max(radar_points)}" if radar_points else "none")
    )
    print("labelled objects seen (camera frames x objects): "
          + (", ".join(f"{k}={v}" for k, v in sorted(objects.items())) or "none"))
    return 0 if frames["camera"] and frames["radar"] else 1

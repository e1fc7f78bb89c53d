"""Time the synthetic world on one CPU thread; prints one JSON object.

The target is 10 frames/s at 1920x1080 on one core, a full labelled frame each (image, masks,
boxes, radar and its 3- and 5-frame accumulation), for independent frames and for a live
sequence. Timings on a shared machine are noisy: read the median and p90 together, and compare
runs on one machine.

    .venv/bin/python benchmarks/bench_synth.py --frames 40
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import cv2
import numpy as np

from edge_runtime.synth.world import SynthConfig, SyntheticWorld


def _stats(wall: list[float], cpu: list[float]) -> dict[str, float]:
    """Wall-clock and CPU time per frame: on a busy shared machine the CPU time (this process only)
    is the better estimate of what one free core does."""
    wall_ms, cpu_ms = np.asarray(wall) * 1e3, np.asarray(cpu) * 1e3
    return {"frames_per_s": round(float(1e3 / np.median(wall_ms)), 2), "median_ms": round(float(np.median(wall_ms)), 2),
            "p90_ms": round(float(np.percentile(wall_ms, 90)), 2),
            "cpu_frames_per_s": round(float(1e3 / np.median(cpu_ms)), 2),
            "cpu_median_ms": round(float(np.median(cpu_ms)), 2),
            "frames": len(wall_ms)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=40, help="frames to time for each mode")
    parser.add_argument("--size", default="1920x1080", help="image size WxH")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.frames <= 0:
        parser.error("--frames must be positive")
    cv2.setNumThreads(1)
    width, height = (int(v) for v in args.size.lower().split("x"))
    world = SyntheticWorld(SynthConfig(width=width, height=height, seed=args.seed))
    world.frame(0)  # warm-up: the noise tile and first-call costs

    wall, cpu = [], []
    for index in range(1, args.frames + 1):
        start, start_cpu = time.perf_counter(), time.process_time()
        world.frame(index)
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    independent = _stats(wall, cpu)

    wall, cpu = [], []
    start, start_cpu = time.perf_counter(), time.process_time()
    for event in world.sequence(args.frames / world.config.camera_hz + 1e-6):
        if event.kind == "camera":  # a camera frame's time includes the radar events since the last one
            wall.append(time.perf_counter() - start)
            cpu.append(time.process_time() - start_cpu)
            start, start_cpu = time.perf_counter(), time.process_time()
    sequence = _stats(wall[1:], cpu[1:])
    print(json.dumps({
        "benchmark": "synth",
        "size": f"{width}x{height}",
        "threads": 1,
        "frame": independent,
        "sequence_camera_frame": sequence,
        "load_average_1min": round(os.getloadavg()[0], 2),
        "target_frames_per_s": 10.0,
        "machine": platform.processor() or platform.machine(),
        "note": "shared machine: noisy",
    }))


if __name__ == "__main__":
    main()

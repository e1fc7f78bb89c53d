"""Time the REVP map and the letterbox on one CPU thread; prints one JSON object.

The budget is 2 ms for 1,500 radar points (an accumulated 3-5 frame cloud) at 320x320. Timings on
a shared machine are noisy: read the median and p90 together, and compare runs on one machine.

    .venv/bin/python benchmarks/bench_revp.py --runs 500 --points 1500
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from typing import Callable

import cv2
import numpy as np

from edge_runtime.preprocess.letterbox import letterbox_transform
from edge_runtime.preprocess.revp import RevpConfig, revp_map
from edge_runtime.waterscenes.schema import IMAGE_SIZE, RadarPoints


def _random_cloud(n: int, rng: np.random.Generator) -> RadarPoints:
    """Returns spread over the camera image with plausible values (a few fall off the image)."""
    w, h = IMAGE_SIZE
    return RadarPoints.from_columns(
        timestamp=np.zeros(n),
        range=rng.uniform(1, 150, n),
        elevation=rng.normal(0, 5, n),
        doppler=rng.normal(0, 3, n),
        power=rng.uniform(0, 60, n),
        u=rng.uniform(-20, w + 20, n),
        v=rng.normal(h / 2, h / 6, n),
    )


def _time_ms(fn: Callable[[], object], runs: int, warmup: int) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    samples = np.empty(runs)
    for i in range(runs):
        start = time.perf_counter()
        fn()
        samples[i] = time.perf_counter() - start
    samples *= 1e3
    return {"median_ms": round(float(np.median(samples)), 4), "p90_ms": round(float(np.percentile(samples, 90)), 4),
            "min_ms": round(float(samples.min()), 4), "runs": runs}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=500, help="timed repetitions per case (default 500)")
    parser.add_argument("--warmup", type=int, default=20, help="untimed repetitions first (default 20)")
    parser.add_argument("--points", type=int, default=1500, help="radar points per map (default 1500)")
    parser.add_argument("--size", type=int, nargs=2, default=(320, 320), metavar=("W", "H"),
                        help="model input width and height (default 320 320)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random cloud and image")
    args = parser.parse_args()
    if args.runs < 1 or args.points < 0:
        parser.error("--runs must be at least 1 and --points non-negative")

    cv2.setNumThreads(1)  # the runtime's other stages use the other core
    rng = np.random.default_rng(args.seed)
    transform = letterbox_transform(IMAGE_SIZE, tuple(args.size))
    cloud = _random_cloud(args.points, rng)
    image = rng.integers(0, 256, size=(IMAGE_SIZE[1], IMAGE_SIZE[0], 3), dtype=np.uint8)
    report: dict[str, object] = {
        "benchmark": "revp",
        "points": args.points,
        "input_size": list(args.size),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "machine": platform.processor() or platform.machine(),
    }
    for radius in (0, 1):
        config = RevpConfig(splat_radius=radius)
        report[f"revp_radius_{radius}"] = _time_ms(lambda: revp_map(cloud, transform, config), args.runs, args.warmup)
    report["letterbox_1920x1080"] = _time_ms(lambda: transform.image(image), args.runs, args.warmup)
    print(json.dumps(report))


if __name__ == "__main__":
    main()

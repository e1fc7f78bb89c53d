"""PyTorch eager forward time of ASY-VRNet on the CPU; prints one JSON object.

    .venv/bin/python benchmarks/bench_model.py [--name asy-vrnet-nano] [--size 320x320] [--runs 50]

The paper-size nano model at 320x320, batch 1, 2 threads is the figure to compare (the authors'
released code takes 283 ms on a 2-core CPU like ours: docs/reference.md, "Numbers to compare
against"). Timings on a shared machine are noisy: compare medians from the same machine and moment
only.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from training.model import MODEL_NAMES, build_model  # noqa: E402
from training.model.cli import parse_size  # noqa: E402


def percentile(samples: list[float], fraction: float) -> float:
    ordered = sorted(samples)
    return ordered[min(len(ordered) - 1, round(fraction * (len(ordered) - 1)))]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--name", choices=MODEL_NAMES, default="asy-vrnet-nano")
    parser.add_argument("--size", type=parse_size, default=(320, 320), metavar="HxW", help="default 320x320")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2)")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    height, width = args.size
    model = build_model(args.name, seed=args.seed).eval()
    rng = torch.Generator().manual_seed(args.seed)
    image = torch.randn(args.batch, 3, height, width, generator=rng)
    hits = torch.rand(args.batch, 1, height, width, generator=rng) < 0.02
    radar = torch.where(hits, torch.randn(args.batch, 4, height, width, generator=rng), torch.zeros(1))

    timings_ms: list[float] = []
    with torch.inference_mode():
        for _ in tqdm(range(args.warmup), desc="warm-up", file=sys.stderr, leave=False):
            model(image, radar)
        for _ in tqdm(range(args.runs), desc="timing", file=sys.stderr, leave=False):
            start = time.perf_counter()
            model(image, radar)
            timings_ms.append((time.perf_counter() - start) * 1e3)

    print(
        json.dumps(
            {
                "benchmark": "model_forward_eager",
                "model": args.name,
                "input": {"batch": args.batch, "height": height, "width": width},
                "threads": args.threads,
                "warmup": args.warmup,
                "runs": args.runs,
                "median_ms": round(statistics.median(timings_ms), 2),
                "p90_ms": round(percentile(timings_ms, 0.9), 2),
                "min_ms": round(min(timings_ms), 2),
                "torch": torch.__version__,
                "machine": platform.processor() or platform.machine(),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

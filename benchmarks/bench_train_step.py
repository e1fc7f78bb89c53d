"""Training step time by precision, side by side in one run; prints one JSON object.

    .venv/bin/python benchmarks/bench_train_step.py [--config synthetic-demo] [--data ROOT]
        [--precisions fp32,bf16] [--warmup 3] [--runs 8]

One ``Trainer`` per precision, built from the same config and seed (the same initial weights),
takes whole optimiser steps (forward, the four losses, backward, clipping, SGD, EMA) on the same
batches in turn, so a shared machine's slow moments hit every precision alike. The ratio to the
first precision is the figure to quote. Without ``--data`` a small synthetic dataset at 640x360 is
written to a temporary folder first. bf16 pays off on CPUs with bf16 matrix units (AMX, avx512_bf16);
``cpu_flags`` in the output says which this machine has.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge_runtime.precision import cpu_flags  # noqa: E402
from edge_runtime.synth.cli import write_frames  # noqa: E402
from edge_runtime.synth.world import SynthConfig, SyntheticWorld  # noqa: E402
from training.engine.config import PRECISIONS, ConfigError, load_config  # noqa: E402
from training.engine.trainer import Trainer  # noqa: E402

BF16_FLAGS = ("amx_bf16", "avx512_bf16")


def parse_precisions(text: str) -> list[str]:
    names = [name.strip() for name in text.split(",") if name.strip()]
    unknown = [name for name in names if name not in PRECISIONS]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"choose from {', '.join(PRECISIONS)}, comma-separated; got {text!r}")
    return names


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="synthetic-demo", help="config name or file (default synthetic-demo)")
    parser.add_argument("--data", type=Path, help="WaterScenes root with a train split (default: synthesise --frames)")
    parser.add_argument("--frames", type=int, default=16, help="frames to synthesise without --data (default 16)")
    parser.add_argument("--precisions", type=parse_precisions, default=["fp32", "bf16"], help="default fp32,bf16")
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (default 2)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed steps per precision (default 3)")
    parser.add_argument("--runs", type=int, default=8, help="timed steps per precision (default 8)")
    args = parser.parse_args()
    if args.runs < 1 or args.warmup < 0 or args.frames < 1:
        parser.error("--runs must be >= 1, --warmup >= 0 and --frames >= 1")

    torch.set_num_threads(args.threads)
    config = load_config(args.config).replace("train", val_every=0)
    with tempfile.TemporaryDirectory(prefix="bench-train-step-") as scratch:
        data = args.data
        if data is None:
            data = Path(scratch) / "data"
            write_frames(SyntheticWorld(SynthConfig(width=640, height=360, seed=0)), data, ["train"] * args.frames)
        try:
            trainers = {
                name: Trainer(config.replace("train", precision=name), data, Path(scratch) / f"run-{name}")
                for name in args.precisions
            }
        except ConfigError as error:  # fp16 on a CPU, a missing split: the trainer's own words
            print(f"bench_train_step: {error}", file=sys.stderr)
            return 2
        first = trainers[args.precisions[0]]
        batches = [batch for batch, _ in zip(first.train_loader, range(args.warmup + args.runs))]
        timings_s: dict[str, list[float]] = {name: [] for name in trainers}
        losses: dict[str, float] = {}
        for step in tqdm(range(args.warmup + args.runs), desc="steps", file=sys.stderr, leave=False):
            batch = batches[step % len(batches)]
            for name, trainer in trainers.items():
                start = time.perf_counter()
                result = trainer.train_step(batch)
                if step >= args.warmup:
                    timings_s[name].append(time.perf_counter() - start)
                losses[name] = result["total"]

    medians = {name: statistics.median(samples) for name, samples in timings_s.items()}
    reference = medians[args.precisions[0]]
    print(
        json.dumps(
            {
                "benchmark": "train_step",
                "config": args.config,
                "batch": config.train.batch,
                "input_size_wh": list(config.data.input_size),
                "threads": args.threads,
                "warmup": args.warmup,
                "runs": args.runs,
                "precisions": [
                    {
                        "precision": name,
                        "median_s": round(medians[name], 3),
                        "p90_s": round(float(np.percentile(timings_s[name], 90)), 3),
                        "ratio_to_first": round(medians[name] / reference, 3),
                        "last_total_loss": round(losses[name], 4),
                    }
                    for name in trainers
                ],
                "cpu_flags": sorted(set(BF16_FLAGS) & cpu_flags()),
                "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                "torch": torch.__version__,
                "machine": platform.processor() or platform.machine(),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

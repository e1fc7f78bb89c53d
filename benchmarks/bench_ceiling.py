"""How close our exported models run to this CPU's convolution rate; prints one JSON object.

    .venv/bin/python benchmarks/bench_ceiling.py [--model FP32.onnx --model INT8.onnx] [--runs 30]
        [--warmup 3] [--threads 2]

The reference is a plain stack of 3x3 convolution + BatchNorm + ReLU blocks (strided stem, then
four stages at strides 4-32, channels doubling as the map halves) sized to the same executed FLOPs
as the first model at its input size, counted the same way (``training.model.summary``: 2 x MACs
of convolutions, linear layers and matmuls). It is exported to ONNX and timed with onnxruntime in
the same session settings as the runtime's, round robin with our models (each timed iteration
runs every candidate once), so a busy machine slows all alike. ``ratio`` = our median / the
reference's median: the figure of record, since absolute times on a shared machine swing by 2x.
Default models: the bundled FP32 and INT8 files.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge_runtime.bench.model import _stats as stats  # noqa: E402
from edge_runtime.config import BUNDLED_MODEL  # noqa: E402
from edge_runtime.inference import OnnxModel, session_options  # noqa: E402
from edge_runtime.model_metadata import ModelMetadata  # noqa: E402
from edge_runtime.precision import model_pair  # noqa: E402
from training.export.export import quiet_exporter  # noqa: E402
from training.model import build_model  # noqa: E402
from training.model.config import PAPER_FAITHFUL  # noqa: E402
from training.model.summary import count_flops_by_module, summarize  # noqa: E402

STAGE_STRIDES = (4, 8, 16, 32)


def conv_flops(in_channels: int, out_channels: int, height: int, width: int) -> int:
    """2 x MACs of a 3x3 convolution producing (out_channels, height, width)."""
    return 2 * 9 * in_channels * out_channels * height * width


@dataclass(frozen=True)
class ReferenceShape:
    """Stem 3 -> width/2 (stride 2) -> width (stride 4), then `layers` blocks spread over four
    stages (earlier stages take the remainder), stage i at width * 2^i, its first block strided."""

    width: int
    layers: int

    def per_stage(self) -> list[int]:
        base, extra = divmod(self.layers, len(STAGE_STRIDES))
        return [base + (i < extra) for i in range(len(STAGE_STRIDES))]

    def flops(self, height: int, width: int) -> int:
        half = self.width // 2
        total = conv_flops(3, half, height // 2, width // 2) + conv_flops(half, self.width, height // 4, width // 4)
        channels = self.width
        for stage, (stride, count) in enumerate(zip(STAGE_STRIDES, self.per_stage())):
            out = self.width * 2**stage
            for _ in range(count):
                total += conv_flops(channels, out, height // stride, width // stride)
                channels = out
        return total


def reference_shape(target_flops: int, height: int, width: int) -> ReferenceShape:
    """The shape whose FLOPs are nearest the target: width a multiple of 8, two to six blocks per
    stage (a ResNet-like depth: neither a few huge layers nor a hundred thin ones)."""
    stages = len(STAGE_STRIDES)
    shapes = [ReferenceShape(w, n) for w in range(8, 513, 8) for n in range(2 * stages, 6 * stages + 1)]
    return min(shapes, key=lambda shape: abs(shape.flops(height, width) - target_flops))


def conv_block(in_channels: int, out_channels: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False),
                         nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))


def reference_network(shape: ReferenceShape) -> nn.Sequential:
    half = shape.width // 2
    layers = [conv_block(3, half, 2), conv_block(half, shape.width, 2)]
    channels = shape.width
    for stage, count in enumerate(shape.per_stage()):
        out = shape.width * 2**stage
        for block in range(count):
            layers.append(conv_block(channels, out, 2 if stage and block == 0 else 1))
            channels = out
    return nn.Sequential(*layers).eval()


def export_reference(network: nn.Module, height: int, width: int, out: Path) -> None:
    with quiet_exporter(), torch.no_grad():
        program = torch.onnx.export(network, (torch.zeros(1, 3, height, width),), dynamo=True, external_data=False,
                                    verbose=False, input_names=["image"])
    program.save(str(out), external_data=False)


def model_flops(metadata: ModelMetadata) -> int:
    """Executed FLOPs of the model the file was exported from, at its input size."""
    section = metadata.source.get("config", {}).get("model", {})
    network = build_model(metadata.model_name, len(metadata.detection_classes), len(metadata.segmentation_classes),
                          seed=0, **section.get("switches", {}))
    width, height = metadata.input_size
    return summarize(network, height, width).flops


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", action="append", type=Path, default=[], metavar="FILE.onnx",
                        help="an exported model to time; repeat (default: the bundled FP32 and INT8 files); the "
                             "first one's FLOPs at its input size size the reference (give models of one input size)")
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads (default 2)")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--runs", type=int, default=30)
    args = parser.parse_args()
    paths = args.model or list(model_pair(BUNDLED_MODEL))
    for path in paths:
        if not path.is_file():
            parser.error(f"{path}: no such model file (export one with `usv-train export`)")
    if args.runs < 1 or args.warmup < 0 or args.threads < 1:
        parser.error("--runs and --threads must be >= 1, --warmup >= 0")

    ours = [OnnxModel(path, intra_op_threads=args.threads) for path in paths]
    metadata = ours[0].metadata
    width, height = metadata.input_size
    for path, model in zip(paths, ours):
        if model.metadata.input_size != metadata.input_size:
            parser.error(f"{path} takes {model.metadata.input_size[0]}x{model.metadata.input_size[1]}, {paths[0]} "
                         f"{width}x{height}: one reference serves one input size")
    flops = [model_flops(model.metadata) for model in ours]
    shape = reference_shape(flops[0], height, width)
    network = reference_network(shape)
    reference_input = torch.randn(1, 3, height, width, generator=torch.Generator().manual_seed(0))
    reference_flops = sum(count_flops_by_module(network, (reference_input,)).values())
    with tempfile.TemporaryDirectory() as folder:
        reference_path = Path(folder) / "reference.onnx"
        export_reference(network, height, width, reference_path)
        reference = ort.InferenceSession(str(reference_path), session_options(args.threads, False),
                                         providers=["CPUExecutionProvider"])

    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    revp = np.where(rng.random((1, height, width)) < 0.02, rng.random((4, height, width)), 0).astype(np.float32)
    feed = {"image": reference_input.numpy()}
    runners = [lambda m=model: m.run(image, revp) for model in ours] + [lambda: reference.run(None, feed)]
    samples: list[list[float]] = [[] for _ in runners]
    for iteration in range(args.warmup + args.runs):
        for runner, timings in zip(runners, samples):
            start = time.perf_counter()
            runner()
            if iteration >= args.warmup:
                timings.append((time.perf_counter() - start) * 1e3)

    reference_ms = stats(samples[-1])
    results = []
    for path, model, flops_of_model, timings in zip(paths, ours, flops, samples):
        timing = stats(timings)
        switches = model.metadata.source.get("config", {}).get("model", {}).get("switches", {})
        options = {name: switches[name] for name in PAPER_FAITHFUL if name in switches}  # the speed options
        results.append({"model": str(path), "precision": model.metadata.precision, "options": options,
                        "input": list(model.metadata.input_size), "flops": flops_of_model,
                        "ms": timing, "gflops_per_s": round(flops_of_model / timing["median"] / 1e6, 2),
                        "ratio": round(timing["median"] / reference_ms["median"], 3)})
    print(json.dumps({
        "benchmark": "ceiling",
        "model": metadata.model_name,
        "input": {"height": height, "width": width},
        "threads": args.threads, "warmup": args.warmup, "runs": args.runs,
        "reference": {"kind": "3x3 conv + BN + ReLU stack", "width": shape.width, "blocks": shape.layers + 2,
                      "flops": reference_flops, "ms": reference_ms,
                      "gflops_per_s": round(reference_flops / reference_ms["median"] / 1e6, 2)},
        "results": results,
        "onnxruntime": ort.__version__,
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""`usv-edge bench model`: preprocessing, inference and post-processing times of exported models,
side by side, plus the PyTorch eager model when an installed backend provides it.

Every timed iteration runs each candidate once on the same synthetic camera frame and radar
sweep (round robin), so a noisy neighbour slows all candidates alike. Preprocessing is the
runtime's (letterbox from the camera size, REVP map), inference is ``OnnxModel.run`` (or the
backend's ``run``), post-processing is ``edge_runtime.postprocess`` at the runtime's threshold.

Backends: entry points of group ``usv_edge.bench_backends``; each is a callable
``(metadata: ModelMetadata, *, threads: int) -> runner`` whose runner has ``label`` and
``run(image_bgr, revp) -> RawOutputs``. usv-edge's training package registers "pytorch-eager";
a backend that cannot be imported (torch not installed) is skipped and reported.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from edge_runtime.cli_support import parse_wh
from edge_runtime.config import BUNDLED_MODEL

BACKEND_GROUP = "usv_edge.bench_backends"
SYNTHETIC_FRAMES = 4  # distinct frames cycled through (radar returns differ per frame)
STAGES = ("preprocess", "inference", "postprocess")


class Runner(Protocol):
    label: str

    def run(self, image_bgr: np.ndarray, revp: np.ndarray) -> Any: ...


def positive_int(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive whole number")
    return int(text)


def register(subparsers: argparse._SubParsersAction) -> None:
    default = f"the bundled {BUNDLED_MODEL.name}" if BUNDLED_MODEL.is_file() else "none bundled: required"
    parser = subparsers.add_parser(
        "model",
        help="median and p90 of preprocessing, inference and post-processing per model",
        description=__doc__.split("\n\n")[1] + "\n\nThe PyTorch eager model (same architecture, from the first "
        "model's config) is timed too when torch and usv-edge's training package are installed; --no-torch "
        "leaves it out.",
        epilog="""\
examples:
  usv-edge bench model --model model.onnx --model model.int8.onnx
  usv-edge bench model --model model.onnx --threads 4 --runs 200 --json
  usv-edge bench model --model model.onnx --provider cuda --no-torch
  usv-edge bench model --model model.onnx --compare-provider openvino --no-torch   # CPU and OpenVINO side by side""",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--model", action="append", type=Path, default=[], metavar="FILE.onnx",
                        help=f"exported model to time; repeat to compare (default: {default})")
    parser.add_argument("--threads", type=positive_int, default=2, metavar="N",
                        help="intra-op threads of onnxruntime and torch (default 2)")
    parser.add_argument("--runs", type=positive_int, default=50, metavar="N", help="timed iterations (default 50)")
    parser.add_argument("--warmup", type=int, default=5, metavar="N", help="untimed iterations first (default 5)")
    parser.add_argument("--provider", action="append", default=[], metavar="NAME",
                        help="onnxruntime execution provider, in order of preference (e.g. cuda, tensorrt, "
                             "openvino; default CPU); a missing one falls back to CPU with a warning")
    parser.add_argument("--compare-provider", action="append", default=[], metavar="NAME",
                        help="time every model once more on this provider (CPU fallback), side by side with the "
                             "--provider run; repeat to compare several")
    parser.add_argument("--camera-size", type=parse_wh, default=(1920, 1080), metavar="WxH",
                        help="size of the synthetic camera frames that preprocessing letterboxes (default 1920x1080)")
    parser.add_argument("--spinning", action="store_true",
                        help="let onnxruntime's threads spin while idle (lower latency, burns the cores)")
    parser.add_argument("--no-torch", action="store_true", help="do not time the PyTorch eager model")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    parser.set_defaults(handler=run)


@dataclass
class Candidate:
    """One thing being timed and its samples per stage (milliseconds)."""

    label: str
    backend: str
    runner: Runner
    metadata: Any  # ModelMetadata
    details: dict[str, Any]
    samples: dict[str, list[float]] = field(default_factory=lambda: {stage: [] for stage in STAGES})

    def summary(self) -> dict[str, Any]:
        totals = [sum(values) for values in zip(*(self.samples[s] for s in STAGES))]
        stats = {f"{stage}_ms": _stats(self.samples[stage]) for stage in STAGES}
        return {"label": self.label, "backend": self.backend, **self.details, **stats, "total_ms": _stats(totals)}


def _stats(values: list[float]) -> dict[str, float]:
    return {"median": round(float(np.median(values)), 3), "p90": round(float(np.percentile(values, 90)), 3)}


def load_backends() -> tuple[dict[str, Any], list[dict[str, str]]]:
    """Installed backend factories by name, and the ones that could not be loaded (with why)."""
    from importlib.metadata import entry_points

    factories: dict[str, Any] = {}
    skipped: list[dict[str, str]] = []
    for entry in entry_points(group=BACKEND_GROUP):
        try:
            factories[entry.name] = entry.load()
        except ImportError as error:
            skipped.append({"backend": entry.name, "reason": f"not importable ({error})"})
    return factories, skipped


def synthetic_frames(camera_size: tuple[int, int], count: int) -> list[Any]:
    from edge_runtime.synth.world import SynthConfig, SyntheticWorld

    width, height = camera_size
    world = SyntheticWorld(SynthConfig(width=width, height=height, seed=0))
    return [world.frame(index) for index in range(count)]


def build_candidates(args: argparse.Namespace) -> tuple[list[Candidate], list[dict[str, str]]]:
    from edge_runtime.inference import CPU, OnnxModel

    candidates = []
    provider_lists = [args.provider or [CPU], *([name] for name in args.compare_provider)]
    for path in args.model:
        for providers in provider_lists:
            model = OnnxModel(path, providers=providers, intra_op_threads=args.threads, spinning=args.spinning)
            meta = model.metadata
            on = f", {model.providers[0].removesuffix('ExecutionProvider')}" if len(provider_lists) > 1 else ""
            candidates.append(Candidate(
                f"{path.name} ({meta.precision}{on})", "onnxruntime", model, meta,
                {"model": str(path), "precision": meta.precision, "input_size": list(meta.input_size),
                 "providers": model.providers},
            ))
    skipped: list[dict[str, str]] = []
    if not args.no_torch:
        factories, skipped = load_backends()
        meta = candidates[0].metadata
        for name, factory in factories.items():
            try:
                runner = factory(meta, threads=args.threads)
            except (ValueError, RuntimeError, KeyError, TypeError) as error:
                skipped.append({"backend": name, "reason": str(error)})
                continue
            candidates.append(Candidate(
                f"{name} ({meta.model_name})", name, runner, meta,
                {"model": str(args.model[0]), "precision": "fp32", "input_size": list(meta.input_size)},
            ))
    return candidates, skipped


def time_candidates(candidates: list[Candidate], frames: list[Any], runs: int, warmup: int) -> None:
    """Round robin: iteration i runs every candidate on frame i mod len(frames)."""
    from edge_runtime.inference import prepare_inputs
    from edge_runtime.postprocess import PREDICT_CONF_THRESHOLD, postprocess

    for iteration in range(warmup + runs):
        frame = frames[iteration % len(frames)]
        for candidate in candidates:
            start = time.perf_counter()
            image, revp = prepare_inputs(frame, candidate.metadata)
            prepared = time.perf_counter()
            raw = candidate.runner.run(image, revp)
            inferred = time.perf_counter()
            postprocess(raw.boxes, raw.obj, raw.cls, conf_threshold=PREDICT_CONF_THRESHOLD)
            done = time.perf_counter()
            if iteration >= warmup:
                for stage, (a, b) in zip(STAGES, ((start, prepared), (prepared, inferred), (inferred, done))):
                    candidate.samples[stage].append((b - a) * 1e3)


def print_table(report: dict[str, Any]) -> None:
    width, height = report["camera_size"]
    print(f"{report['runs']} runs after {report['warmup']} warm-up, {report['threads']} threads, camera {width}x{height}, "
          f"onnxruntime {report['onnxruntime']} on {report['machine']}")
    print(f"{'candidate':<44}{'input':>9}  " + "  ".join(f"{s + ' ms':>20}" for s in (*STAGES, "total")))
    print(f"{'':<44}{'':>9}  " + "  ".join(f"{'median':>10}{'p90':>10}" for _ in range(4)))
    for row in report["results"]:
        w, h = row["input_size"]
        cells = [row[f"{stage}_ms"] for stage in (*STAGES, "total")]
        print(f"{row['label']:<44}{f'{h}x{w}':>9}  " + "  ".join(f"{c['median']:>10.2f}{c['p90']:>10.2f}" for c in cells))
    for skip in report["skipped"]:
        print(f"skipped {skip['backend']}: {skip['reason']}")


def run(args: argparse.Namespace) -> int:
    import onnxruntime

    from edge_runtime.inference import ModelInputError, ModelLoadError
    from edge_runtime.model_metadata import MetadataError

    if not args.model:
        if not BUNDLED_MODEL.is_file():
            print(f"usv-edge bench model: error: no --model given and no bundled model at {BUNDLED_MODEL}; "
                  "pass --model FILE.onnx (export one with `usv-train export`)", file=sys.stderr)
            return 2
        args.model = [BUNDLED_MODEL]
    if args.warmup < 0:
        print(f"usv-edge bench model: error: --warmup {args.warmup}: must be >= 0", file=sys.stderr)
        return 2
    try:
        candidates, skipped = build_candidates(args)
        frames = synthetic_frames(args.camera_size, SYNTHETIC_FRAMES)
        time_candidates(candidates, frames, args.runs, args.warmup)
    except (FileNotFoundError, MetadataError, ModelLoadError, ModelInputError, ValueError) as error:
        print(f"usv-edge bench model: error: {error}", file=sys.stderr)
        return 2
    report = {
        "benchmark": "model",
        "runs": args.runs,
        "warmup": args.warmup,
        "threads": args.threads,
        "camera_size": list(args.camera_size),
        "onnxruntime": onnxruntime.__version__,
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "results": [candidate.summary() for candidate in candidates],
        "skipped": skipped,
    }
    if args.json:
        print(json.dumps(report))
    else:
        print_table(report)
    return 0

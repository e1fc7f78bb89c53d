"""Where an exported model's time goes: onnxruntime's profile by op type; prints one JSON object.

    .venv/bin/python benchmarks/profile_model.py [--model FILE.onnx ...] [--runs 10] [--warmup 2] [--threads 2]

Per model: the graph's node count as exported, the node count of onnxruntime's optimised graph
(what a session executes, after its fusions and layout changes), and per op type the executed
nodes, the total time of one run (mean over --runs) and its share of all node time. Default model:
the bundled FP32 file. Profiling adds a little overhead per node: compare shares, not times, with
an unprofiled benchmark (bench_ceiling.py, usv-edge bench model).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge_runtime.config import BUNDLED_MODEL  # noqa: E402
from edge_runtime.inference import session_options  # noqa: E402
from edge_runtime.model_metadata import IMAGE_INPUT, OUTPUTS, RADAR_INPUT, ModelMetadata  # noqa: E402


def profile(path: Path, threads: int, warmup: int, runs: int, folder: Path) -> dict[str, object]:
    metadata = ModelMetadata.from_file(path)
    width, height = metadata.input_size
    options = session_options(threads, False)
    options.optimized_model_filepath = str(folder / f"{path.stem}.optimized.onnx")
    options.enable_profiling = True
    options.profile_file_prefix = str(folder / path.stem)
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    feed = {IMAGE_INPUT: rng.integers(0, 256, (1, height, width, 3), dtype=np.uint8),
            RADAR_INPUT: np.where(rng.random((1, 1, height, width)) < 0.02, rng.random((1, 4, height, width)),
                                  0).astype(np.float32)}
    for _ in range(warmup + runs):
        session.run(list(OUTPUTS), feed)
    events = json.loads(Path(session.end_profiling()).read_text(encoding="utf-8"))
    node_events = [e for e in events if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")]
    # the last `runs` runs of each node; warm-up runs are the first ones
    per_node: dict[str, list[float]] = defaultdict(list)
    op_of: dict[str, str] = {}
    for event in node_events:
        per_node[event["name"]].append(float(event["dur"]))
        op_of[event["name"]] = event["args"]["op_name"]
    time_by_op: dict[str, float] = defaultdict(float)
    nodes_by_op: dict[str, int] = defaultdict(int)
    for name, durations in per_node.items():
        time_by_op[op_of[name]] += float(np.mean(durations[-runs:]))
        nodes_by_op[op_of[name]] += 1
    total_us = sum(time_by_op.values())
    ops = sorted(time_by_op, key=time_by_op.get, reverse=True)
    return {
        "model": str(path),
        "precision": metadata.precision,
        "input": {"height": height, "width": width},
        "graph_nodes": len(onnx.load(str(path), load_external_data=False).graph.node),
        "executed_nodes": len(per_node),
        "node_time_ms": round(total_us / 1e3, 2),
        "ops": [{"op": op, "nodes": nodes_by_op[op], "ms": round(time_by_op[op] / 1e3, 3),
                 "share": round(time_by_op[op] / total_us, 4)} for op in ops],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", action="append", type=Path, default=[], metavar="FILE.onnx",
                        help="an exported model; repeat for several (default: the bundled FP32 file)")
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads (default 2)")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--runs", type=int, default=10)
    args = parser.parse_args()
    paths = args.model or [BUNDLED_MODEL]
    for path in paths:
        if not path.is_file():
            parser.error(f"{path}: no such model file (export one with `usv-train export`)")
    if args.runs < 1 or args.warmup < 0 or args.threads < 1:
        parser.error("--runs and --threads must be >= 1, --warmup >= 0")
    with tempfile.TemporaryDirectory() as folder:
        results = [profile(path, args.threads, args.warmup, args.runs, Path(folder)) for path in paths]
    print(json.dumps({"benchmark": "profile", "threads": args.threads, "warmup": args.warmup, "runs": args.runs,
                      "onnxruntime": ort.__version__, "results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

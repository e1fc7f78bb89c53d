"""benchmarks/bench_ceiling.py: the plain-convolution reference of the same FLOPs, timed with our models."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "bench_ceiling.py"


def load_bench():
    spec = importlib.util.spec_from_file_location("bench_ceiling", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_reference_shape_counts_what_the_flop_counter_counts() -> None:
    bench = load_bench()
    from training.model.summary import count_flops_by_module

    shape = bench.reference_shape(300_000_000, 96, 160)
    counted = sum(count_flops_by_module(bench.reference_network(shape), (torch.zeros(1, 3, 96, 160),)).values())
    assert counted == shape.flops(96, 160)
    assert abs(counted - 300_000_000) / 300_000_000 < 0.03
    assert all(count >= 2 for count in shape.per_stage())


def test_ceiling_json_times_both_bundled_models_and_a_reference_of_their_flops() -> None:
    result = subprocess.run([sys.executable, str(SCRIPT), "--runs", "2", "--warmup", "0"],
                            capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["benchmark"] == "ceiling" and report["runs"] == 2 and report["threads"] == 2
    assert report["input"] == {"height": 192, "width": 320}
    reference = report["reference"]
    assert [row["precision"] for row in report["results"]] == ["fp32", "int8"]
    for row in report["results"]:
        assert abs(reference["flops"] - row["flops"]) / row["flops"] < 0.03
        assert 0 < row["ms"]["median"] <= row["ms"]["p90"]
        assert row["ratio"] == round(row["ms"]["median"] / reference["ms"]["median"], 3)
        assert row["gflops_per_s"] == round(row["flops"] / row["ms"]["median"] / 1e6, 2)
    assert 0 < reference["ms"]["median"] <= reference["ms"]["p90"] and reference["gflops_per_s"] > 0


def test_profile_shares_by_op_type_of_the_bundled_model() -> None:
    result = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "profile_model.py"), "--runs", "1",
                             "--warmup", "0", "--threads", "1"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    (row,) = json.loads(result.stdout)["results"]
    ops = {op["op"]: op for op in row["ops"]}
    assert ops["DeformConv"]["nodes"] == 1 and ops["Conv"]["nodes"] > 10  # the radar attention, the reducers
    assert sum(op["nodes"] for op in row["ops"]) == row["executed_nodes"] < row["graph_nodes"]
    assert abs(sum(op["share"] for op in row["ops"]) - 1) < 0.01
    assert [op["ms"] for op in row["ops"]] == sorted((op["ms"] for op in row["ops"]), reverse=True)

"""`usv-edge bench model`: one JSON object with median and p90 per stage for each model and for the
PyTorch eager model, which edge_runtime finds through the usv_edge.bench_backends entry point."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from edge_runtime import cli as edge_cli
from helpers import require_openvino_cpu

STAGES = ("preprocess_ms", "inference_ms", "postprocess_ms", "total_ms")


def test_bench_model_json_side_by_side(exported: Path, tmp_path: Path) -> None:
    # cwd away from the checkout: a stale usv_edge.egg-info there would shadow the installed entry points
    result = subprocess.run(
        [sys.executable, "-m", "edge_runtime.cli", "bench", "model", "--model", str(exported), "--model", str(exported),
         "--json", "--runs", "3", "--warmup", "1", "--camera-size", "320x180"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["runs"] == 3 and report["threads"] == 2 and report["camera_size"] == [320, 180]
    backends = [row["backend"] for row in report["results"]]
    assert backends[:2] == ["onnxruntime", "onnxruntime"]
    assert "pytorch-eager" in backends, (
        f"no PyTorch row (skipped: {report['skipped']}); reinstall the package (pip install -e .) so the "
        "usv_edge.bench_backends entry point is registered"
    )
    for row in report["results"]:
        assert row["input_size"] == [64, 64]
        for stage in STAGES:
            assert 0 < row[stage]["median"] <= row[stage]["p90"]
        assert all(row["total_ms"]["median"] >= row[stage]["median"] for stage in STAGES[:3])
    assert report["results"][0]["providers"] == ["CPUExecutionProvider"]


def test_bench_model_table_without_torch(exported: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert edge_cli.main(["bench", "model", "--model", str(exported), "--runs", "2", "--warmup", "0", "--no-torch",
                          "--camera-size", "160x90"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "2 runs after 0 warm-up" in lines[0]
    rows = [line for line in lines if line.startswith(exported.name)]
    assert len(rows) == 1 and "64x64" in rows[0] and not any("pytorch" in line for line in lines)



def test_bench_model_compares_providers_side_by_side(exported: Path, capsys: pytest.CaptureFixture[str]) -> None:
    require_openvino_cpu()
    assert edge_cli.main(["bench", "model", "--model", str(exported), "--compare-provider", "openvino", "--runs", "2",
                          "--warmup", "0", "--no-torch", "--camera-size", "160x90", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["results"]
    assert [row["providers"][0] for row in rows] == ["CPUExecutionProvider", "OpenVINOExecutionProvider"]
    assert rows[0]["label"] == f"{exported.name} (fp32, CPU)" and rows[1]["label"] == f"{exported.name} (fp32, OpenVINO)"
    assert all(0 < row["inference_ms"]["median"] for row in rows)

def test_bench_model_names_a_missing_model(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "absent.onnx"
    assert edge_cli.main(["bench", "model", "--model", str(missing), "--runs", "1"]) == 2
    assert str(missing) in capsys.readouterr().err

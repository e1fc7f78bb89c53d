"""`usv-train model summary`: the installed console script, as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from training import cli as train_cli

BIN = Path(sys.executable).parent / "usv-train"


def test_summary_json_reports_every_part_and_the_paper_size() -> None:
    result = subprocess.run(
        [str(BIN), "model", "summary", "--name", "asy-vrnet-nano", "--size", "320x320", "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["input"] == {"height": 320, "width": 320}
    parts = summary["parts"]
    assert list(parts) == ["backbone", "fusion", "neck", "heads"]
    assert sum(p["parameters"] for p in parts.values()) == summary["total"]["parameters"]
    assert sum(p["flops"] for p in parts.values()) == summary["total"]["flops"]
    assert abs(summary["total"]["parameters"] - 4.12e6) / 4.12e6 <= 0.03
    # Executed FLOPs: the point-space clustering skips the per-point value projection that the
    # paper's layer-shape count (3.26 G) includes, so nano runs 2.65 G; 0.7-1.15 of the paper's.
    assert 0.7 <= summary["total"]["flops"] / 3.26e9 <= 1.15


def test_summary_of_an_ablation_and_a_non_square_size(capsys: pytest.CaptureFixture[str]) -> None:
    assert train_cli.main(["model", "summary", "--size", "256x320", "--ablation", "camera-only", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["ablations"] == ["camera-only"]
    assert summary["parts"]["fusion"] == {"parameters": 0, "flops": 0}
    assert summary["input"] == {"height": 256, "width": 320}


def test_summary_refuses_a_size_that_is_not_a_multiple_of_32() -> None:
    result = subprocess.run(
        [str(BIN), "model", "summary", "--size", "300x320"], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 2
    assert "multiples of 32" in result.stderr


def test_summary_table_names_every_part(capsys: pytest.CaptureFixture[str]) -> None:
    assert train_cli.main(["model", "summary", "--size", "64x96", "--ablation", "no-rim"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "asy-vrnet-nano (no-rim) at 64x96"
    assert [line.split()[0] for line in lines[2:]] == ["backbone", "fusion", "neck", "heads", "total"]


def test_importing_the_cli_does_not_load_torch() -> None:
    code = "import sys, training.cli; sys.exit(1 if 'torch' in sys.modules else 0)"
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0

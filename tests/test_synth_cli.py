"""`usv-train synth`: writes a dataset that `usv-train dataset check` passes, and explains bad input."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

from edge_runtime.synth import cli
from edge_runtime.synth.conditions import CONDITION_NAMES
from edge_runtime.waterscenes.schema import DETECTION_CLASSES

check = pytest.importorskip("edge_runtime.waterscenes.check", reason="the dataset check module is not there yet")


def parser() -> argparse.ArgumentParser:
    root = argparse.ArgumentParser(prog="usv-train")
    cli.register(root.add_subparsers(dest="command", required=True))
    return root


def run(*argv: str) -> int:
    args = parser().parse_args(["synth", *argv])
    return args.handler(args)


def test_synth_writes_a_dataset_the_check_passes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "synth"
    assert run("--out", str(root), "--frames", "10", "--seed", "3", "--size", "320x180", "--split", "0.6,0.2,0.2") == 0
    report = check.check_dataset(root)
    assert report.problems == []
    assert report.frames == report.usable_frames == 10
    assert report.split_lines == {"train": 6, "val": 2, "test": 2}
    assert set(report.conditions) >= {"time", "lighting", "weather", "waterway", "fog", "rain", "droplets"}
    assert all(report.masks[kind]["present"] == 10 for kind in ("semantic", "free_space", "waterline"))
    summary = capsys.readouterr().out
    written = {name: int(summary.split(f"{name} ")[-1].split(",")[0]) for name in DETECTION_CLASSES}
    assert written == report.boxes_per_class and sum(written.values()) > 10


def test_conditions_restrict_what_is_written(tmp_path: Path) -> None:
    root = tmp_path / "night"
    assert run("--out", str(root), "--frames", "3", "--size", "160x90", "--conditions", "night,fog") == 0
    report = check.check_dataset(root)
    assert report.problems == [] and report.conditions["time"] == {"night": 3}
    assert "0" not in report.conditions["fog"]


def test_refuses_a_non_empty_root(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "old.txt").write_text("x")
    assert run("--out", str(tmp_path), "--frames", "1") == 2
    assert "not an empty directory" in capsys.readouterr().err


@pytest.mark.parametrize("option,value,message", [
    ("--conditions", "night,nite", "unknown condition 'nite'"),
    ("--split", "0.8,0.3,0.1", "adding up to 1"),
    ("--size", "big", "WxH"),
])
def test_bad_options_are_explained(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], option: str, value: str, message: str
) -> None:
    with pytest.raises(SystemExit):
        run("--out", str(tmp_path / "x"), "--frames", "1", option, value)
    assert message in capsys.readouterr().err


def test_help_lists_every_condition(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        parser().parse_args(["synth", "--help"])
    text = capsys.readouterr().out
    assert all(name in text for name in CONDITION_NAMES)


def test_split_assignment_is_exact_and_seeded() -> None:
    a = cli.assign_splits(20, (0.7, 0.2, 0.1), seed=1)
    assert (a.count("train"), a.count("val"), a.count("test")) == (14, 4, 2)
    assert a == cli.assign_splits(20, (0.7, 0.2, 0.1), seed=1) != cli.assign_splits(20, (0.7, 0.2, 0.1), seed=2)


def test_generated_data_of_every_condition_checks_clean(tmp_path: Path) -> None:
    """No warning of the check on our own data, whatever the conditions; frame 5 of seed 0 had a
    rain return that ego-motion compensation put behind the camera, written with empty u, v."""
    from edge_runtime.synth.world import SynthConfig, SyntheticWorld
    from edge_runtime.waterscenes.writer import WaterScenesWriter

    worlds = [(SyntheticWorld(SynthConfig(width=160, height=90, conditions=(name,))), range(2))
              for name in CONDITION_NAMES]
    worlds.append((SyntheticWorld(SynthConfig(width=160, height=90, seed=0)), range(4, 5)))
    root = tmp_path / "every-condition"
    with WaterScenesWriter(root) as writer:
        for number, (world, indices) in enumerate(worlds, start=1):
            for index in indices:
                sample = world.frame(index)
                sample.frame_id = f"{number:02d}{index:03d}"
                writer.write(sample, "train")
    result = subprocess.run([str(Path(sys.executable).parent / "usv-train"), "dataset", "check", str(root), "--json"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["problems"] == [] and report["usable_frames"] == 2 * len(CONDITION_NAMES) + 1

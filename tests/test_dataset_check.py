"""`usv-train dataset check`: every malformed input is listed with its file and reason, never
crashed on; exit codes and --json through the real console script."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_waterscenes_reader import make_sample

from edge_runtime.waterscenes.check import CheckReport, check_dataset, format_report
from edge_runtime.waterscenes.writer import WaterScenesWriter

USV_TRAIN = Path(sys.executable).parent / "usv-train"
IDS = ["00001", "00002", "00003", "00004", "00005", "00006", "00007", "00008"]


def write_dataset(root: Path) -> Path:
    with WaterScenesWriter(root) as writer:
        for index, frame_id in enumerate(IDS):
            sample = make_sample(frame_id, index, masks=index != 1)
            sample.conditions = {"time": "night" if index % 2 else "daytime", "weather": "sunny"}
            writer.write(sample, "val" if index == 0 else "train")
    return root


def problems_of(report: CheckReport, file: str) -> list[tuple[str, bool]]:
    return [(p.reason, p.fatal) for p in report.problems if p.file == file]


def test_clean_dataset_statistics(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ws")
    report = check_dataset(root)
    assert report.problems == []
    assert report.frames == report.usable_frames == len(IDS) and report.usable
    expected_boxes = {name: 0 for name in report.boxes_per_class}
    for index in range(len(IDS)):
        for cls in make_sample(IDS[index], index).boxes.classes.tolist():
            expected_boxes[list(expected_boxes)[cls]] += 1
    assert report.boxes_per_class == expected_boxes
    counts = [len(make_sample(frame_id, index).radar) for index, frame_id in enumerate(IDS)]
    assert report.radar_points["radar"] == {"frames": 8, "min": min(counts), "median": float(np.median(counts)), "max": max(counts)}
    assert report.radar_points["radar_5"]["min"] == 70
    assert report.masks["semantic"] == {"present": 7, "missing": 1}
    assert report.conditions == {"time": {"daytime": 4, "night": 4}, "weather": {"sunny": 8}}
    assert report.split_lines == {"train": 7, "val": 1}
    assert check_dataset(root, "val").frames == 1


def test_every_malformed_input_is_reported_not_crashed_on(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ws")
    radar = (root / "radar/00001.csv").read_text().splitlines()
    (root / "radar/00001.csv").write_text("\n".join([*radar[:3], radar[3][:25], *radar[4:]]) + "\n")  # truncated row
    fields = radar[2].split(",")
    fields[6] = "starboard"
    (root / "radar/00002.csv").write_text("\n".join([radar[0], radar[1], ",".join(fields)]) + "\n")  # text field
    fields = radar[2].split(",")
    fields[3] = "nan"
    (root / "radar/00003.csv").write_text("\n".join([radar[0], ",".join(fields), radar[1]]) + "\n")  # NaN
    (root / "detection/yolo/00004.txt").write_text("1 0.5 0.5 0.1 0.1\n9 0.5 0.5 0.2 0.2\n")  # class 9
    (root / "detection/yolo/00005.txt").write_text("3 0.95 0.5 0.3 0.2\n")  # past the right edge
    (root / "calib/00006.txt").write_text("T" + " 1" * 15 + "\nP" + " 1" * 12 + "\n")  # 15 numbers
    (root / "image/00007.jpg").write_bytes(np.random.default_rng(0).integers(0, 256, 300, dtype=np.uint8).tobytes())
    with (root / "train.txt").open("a") as f:
        f.write("00042\n")  # names a missing frame
    (root / "radar_5_frames/00008.csv").write_text("timestamp,range\n1,2,3\n")  # only breaks radar_frames=5

    report = check_dataset(root)

    truncated_fields, header_fields = len(radar[3][:25].split(",")), len(radar[0].split(","))
    assert problems_of(report, "radar/00001.csv") == [
        (f"line 4: {truncated_fields} fields but the header names {header_fields} (truncated or merged row?)", True)
    ]
    [(reason, fatal)] = problems_of(report, "radar/00002.csv")
    assert reason == "line 3, column 'x': 'starboard' is not a number" and fatal
    [(reason, fatal)] = problems_of(report, "radar/00003.csv")
    assert "NaN values in columns azimuth (1)" in reason and not fatal
    assert problems_of(report, "detection/yolo/00004.txt") == [
        ("line 2: class id 9 out of range 0..6 (0 pier, 1 buoy, 2 sailor, 3 ship, 4 boat, 5 vessel, 6 kayak)", True)
    ]
    [(reason, fatal)] = problems_of(report, "detection/yolo/00005.txt")
    assert "box 1 (ship)" in reason and "outside the 64x48 image" in reason and not fatal
    assert problems_of(report, "calib/00006.txt") == [("line 1: 15 numbers after the key, expected 16 (T_camera_radar)", True)]
    [(reason, fatal)] = problems_of(report, "image/00007.jpg")
    assert reason.startswith("not a JPEG or PNG image") and fatal
    assert problems_of(report, "train.txt") == [("line 8: frame '00042' has no image/00042.jpg", False)]
    [(reason, fatal)] = problems_of(report, "radar_5_frames/00008.csv")
    assert "line 2" in reason and "radar_frames=5" in reason and not fatal

    assert {p.frame_id for p in report.problems if p.fatal} == {"00001", "00002", "00004", "00006", "00007"}
    assert report.frames == 8 and report.usable_frames == 3 and report.usable
    text = format_report(report)
    assert "FATAL  calib/00006.txt: line 1: 15 numbers" in text and "usable: 3 of 8 frames" in text


def test_broken_class_mapping_makes_the_dataset_unusable(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ws")
    (root / "semantic/label_mapping.txt").write_text("0 background\n0 water\n")
    report = check_dataset(root)
    [problem] = report.problems
    assert problem.file == "semantic/label_mapping.txt" and "index 0 given twice" in problem.reason and problem.fatal
    assert report.usable_frames == 8 and not report.usable  # frames fine, masks uninterpretable


def run_check(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(USV_TRAIN), "dataset", "check", *args], capture_output=True, text=True, timeout=120)


def test_cli_json_and_exit_codes(tmp_path: Path) -> None:
    root = write_dataset(tmp_path / "ws")
    (root / "image/00003.jpg").write_bytes(b"GIF89a not a jpeg")
    result = run_check(str(root), "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)  # exactly one JSON object on stdout
    assert report["frames"] == 8 and report["usable_frames"] == 7 and report["usable"] is True
    assert report["problems"][0]["file"] == "image/00003.jpg" and report["problems"][0]["fatal"] is True

    result = run_check(str(root), "--split", "val")
    assert result.returncode == 0, result.stderr
    assert "usable: 1 of 1 frames" in result.stdout and "boxes" in result.stdout

    for frame_id in ("00001", "00002"):
        (root / f"calib/{frame_id}.txt").unlink()
    for frame_id in IDS[2:]:
        (root / f"radar/{frame_id}.csv").write_text("")
    result = run_check(str(root), "--json")
    assert result.returncode == 2
    report = json.loads(result.stdout)
    assert report["usable_frames"] == 0 and report["usable"] is False
    reasons = {(p["file"], p["reason"]) for p in report["problems"]}
    assert ("calib/00001.txt", "file missing") in reasons
    assert any(file == "radar/00005.csv" and reason.startswith("empty file") for file, reason in reasons)


@pytest.mark.parametrize("setup", ["missing", "no-image-folder", "unknown-split"])
def test_cli_not_a_dataset_exits_2(tmp_path: Path, setup: str) -> None:
    if setup == "no-image-folder":
        (tmp_path / "radar").mkdir()
    if setup == "unknown-split":
        write_dataset(tmp_path)
        (tmp_path / "test.txt").unlink(missing_ok=True)
    root = tmp_path / "absent" if setup == "missing" else tmp_path
    result = run_check(str(root), *(["--split", "test"] if setup == "unknown-split" else []))
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr
    assert "NOT USABLE" in result.stdout
    expected = {"missing": "no such folder", "no-image-folder": "no image/ folder", "unknown-split": "test.txt: no such split file"}
    assert expected[setup] in result.stdout
    fatal = next(line for line in result.stdout.splitlines() if line.lstrip().startswith("FATAL"))
    assert fatal.count(str(root)) <= 1, fatal  # the path once, not "ROOT: ROOT: no such folder"

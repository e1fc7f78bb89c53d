"""`usv-train dataset check`: read every file of a WaterScenes dataset and list what is wrong.

A frame is usable when ``WaterScenes.load(frame_id)`` would succeed on it and its labels can be
trusted: image, radar and calibration readable, labels and masks parseable. Everything else found
(NaN radar values, boxes past the image edge, split lines naming missing frames, ...) is a
warning. Nothing here raises on a bad file: each fault becomes a ``Problem`` with its file.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TypeVar

import cv2
import numpy as np
from tqdm import tqdm

from edge_runtime.waterscenes import formats
from edge_runtime.waterscenes.formats import FormatError
from edge_runtime.waterscenes.reader import (
    FRAME_FOLDERS,
    MASK_FIELDS,
    RADAR_FIELDS,
    SPLIT_NAMES,
    FrameFiles,
    WaterScenes,
    list_folder,
)
from edge_runtime.waterscenes.schema import DETECTION_CLASSES, SEMANTIC_CLASSES, SEMANTIC_IGNORE, WATER_CLASS

ROWS_LISTED_PER_FILE = 20  # a file with thousands of bad rows gets a count, not thousands of lines
PROGRESS_MIN_FRAMES = 200
BOX_TOLERANCE_PX = 1.0  # YOLO's 6 decimals and rounding put exact edge boxes a hair outside
T = TypeVar("T")


@dataclass
class Problem:
    """One fault: ``file`` relative to the root; ``fatal`` makes its frame (or, with no frame, the
    whole dataset) unusable."""

    file: str
    reason: str
    fatal: bool
    frame_id: str | None = None

    def __str__(self) -> str:
        return f"{'FATAL' if self.fatal else 'warn '}  {self.file}: {self.reason}"


@dataclass
class CheckReport:
    root: str
    split: str | None = None
    frames: int = 0
    usable_frames: int = 0
    boxes_per_class: dict[str, int] = field(default_factory=lambda: dict.fromkeys(DETECTION_CLASSES, 0))
    radar_points: dict[str, dict[str, float]] = field(default_factory=dict)  # "radar" etc -> min/median/max
    masks: dict[str, dict[str, int]] = field(
        default_factory=lambda: {kind: {"present": 0, "missing": 0} for kind in MASK_FIELDS}
    )
    conditions: dict[str, dict[str, int]] = field(default_factory=dict)
    split_lines: dict[str, int] = field(default_factory=dict)
    semantic_classes: tuple[str, ...] = SEMANTIC_CLASSES
    problems: list[Problem] = field(default_factory=list)

    @property
    def usable(self) -> bool:
        dataset_fatal = any(p.fatal and p.frame_id is None for p in self.problems)
        return self.usable_frames > 0 and not dataset_fatal

    def to_dict(self) -> dict:
        result = asdict(self)
        result["usable"] = self.usable
        result["unusable_frames"] = self.frames - self.usable_frames
        result["semantic_classes"] = list(self.semantic_classes)
        return result


class _FrameCheck:
    """The checks of one frame, collecting problems and statistics into the report."""

    def __init__(self, report: CheckReport, root: Path, files: FrameFiles) -> None:
        self.report, self.root, self.files = report, root, files
        self.fatal = False

    def problem(self, path: Path | str, reason: str, fatal: bool) -> None:
        path = Path(path)
        shown = path.relative_to(self.root).as_posix() if path.is_relative_to(self.root) else str(path)
        self.report.problems.append(Problem(shown, reason, fatal, self.files.frame_id))
        self.fatal |= fatal

    def attempt(self, path: Path, fatal: bool, read: Callable[[], T]) -> T | None:
        try:
            return read()
        except FormatError as error:
            self.problem(error.path, error.detail, fatal)
        except (OSError, ValueError, cv2.error) as error:
            self.problem(path, f"cannot read: {type(error).__name__}: {error}", fatal)
        return None

    def required(self, field_name: str) -> Path | None:
        path = getattr(self.files, field_name)
        if path is None:
            folder, suffixes = FRAME_FOLDERS[field_name]
            self.problem(self.root / folder / f"{self.files.frame_id}{suffixes[0]}", "file missing", fatal=True)
        return path


def _radar(check: _FrameCheck, path: Path, frames: int, counts: list[int]) -> None:
    """Single-frame radar faults are fatal; accumulated ones only break loading with that count."""
    fatal = frames == 1
    rows: list[FormatError] = []
    points = check.attempt(path, fatal, lambda: formats.read_radar_csv(path, problems=rows))
    consequence = "" if fatal else f" (loading with radar_frames={frames} fails for this frame)"
    for error in rows[:ROWS_LISTED_PER_FILE]:
        check.problem(path, error.detail + consequence, fatal)
    if len(rows) > ROWS_LISTED_PER_FILE:
        check.problem(path, f"and {len(rows) - ROWS_LISTED_PER_FILE} more malformed rows", fatal)
    if points is None:
        return
    counts.append(len(points))
    nan = np.isnan(points.data)
    # a column that is NaN throughout is one the file does not have (e.g. comp_height)
    per_column = nan.sum(axis=0)
    partial = [(name, int(count)) for name, count in zip(points.columns, per_column) if 0 < count < len(points)]
    if partial:
        first_row = int(np.flatnonzero(nan[:, [points.columns.index(n) for n, _ in partial]].any(axis=1))[0]) + 1
        columns = ", ".join(f"{name} ({count})" for name, count in partial)
        check.problem(path, f"NaN values in columns {columns}; first in data row {first_row}", fatal=False)


def _boxes(check: _FrameCheck, size: tuple[int, int] | None) -> None:
    files = check.files
    if files.yolo is None and files.xml is None:
        folder = FRAME_FOLDERS["yolo"][0]
        path = check.root / folder / f"{files.frame_id}.txt"
        check.problem(path, "no YOLO or VOC label file: read as no objects", False)
        return
    if files.yolo is not None:
        if size is None:
            return  # pixel boxes need the image size; the image problem is already listed
        path = files.yolo
        boxes = check.attempt(path, True, lambda: formats.read_yolo(path, size))
        if boxes is not None and files.xml is not None:
            voc = check.attempt(files.xml, False, lambda: formats.read_voc_xml(files.xml))
            if voc is not None and not np.array_equal(voc.classes, boxes.classes):
                classes = f"lists classes {voc.classes.tolist()}, the YOLO file {boxes.classes.tolist()}"
                check.problem(files.xml, classes, False)
    else:
        path = files.xml
        boxes = check.attempt(path, True, lambda: formats.read_voc_xml(path))
    if boxes is None:
        return
    for cls in boxes.classes.tolist():
        check.report.boxes_per_class[DETECTION_CLASSES[cls]] += 1
    if size is not None:
        width, height = size
        x1, y1, x2, y2 = boxes.xyxy.T
        margin = BOX_TOLERANCE_PX
        outside = (x1 < -margin) | (y1 < -margin) | (x2 > width + margin) | (y2 > height + margin)
        for index in np.flatnonzero(outside).tolist():
            box = ", ".join(f"{v:.1f}" for v in boxes.xyxy[index])
            check.problem(path, f"box {index + 1} ({DETECTION_CLASSES[boxes.classes[index]]}) at x1,y1,x2,y2 = {box} "
                          f"lies outside the {width}x{height} image", False)


def _masks(check: _FrameCheck, size: tuple[int, int] | None, class_counts: dict[str, int]) -> None:
    for kind in MASK_FIELDS:
        path = getattr(check.files, kind)
        check.report.masks[kind]["missing" if path is None else "present"] += 1
        if path is None:
            continue
        values = check.attempt(path, True, lambda: formats.read_mask(path))
        if values is None:
            continue
        if size is not None and (values.shape[1], values.shape[0]) != size:
            check.problem(path, f"mask is {values.shape[1]}x{values.shape[0]}, the image {size[0]}x{size[1]}", True)
        allowed = class_counts[kind]
        beyond = values[values >= allowed]  # usually empty: the cheap test first
        unexpected = [int(v) for v in np.unique(beyond) if v != SEMANTIC_IGNORE] if beyond.size else []
        if unexpected:
            consequence = "name no class: read as ignore" if kind == "semantic" else "read as 1"
            check.problem(path, f"values {unexpected} (0..{allowed - 1} expected) {consequence}", False)


def _frame(report: CheckReport, dataset: WaterScenes, frame_id: str, class_counts: dict[str, int],
           radar_counts: dict[str, list[int]]) -> bool:
    files = dataset.files(frame_id)
    check = _FrameCheck(report, dataset.root, files)
    image = check.required("image")
    size = check.attempt(image, True, lambda: formats.verify_image(image)) if image is not None else None
    radar = check.required("radar")
    if radar is not None:
        _radar(check, radar, 1, radar_counts["radar"])
    for frames, field_name in RADAR_FIELDS.items():
        path = getattr(files, field_name)
        if frames != 1 and path is not None:
            _radar(check, path, frames, radar_counts[field_name])
    calib_path = check.required("calib")
    calib = check.attempt(calib_path, True, lambda: formats.read_calib(calib_path)) if calib_path is not None else None
    if calib is not None and not np.allclose(calib.T_camera_radar[3], [0, 0, 0, 1]):
        check.problem(calib_path, f"T_camera_radar's last row is {calib.T_camera_radar[3].tolist()}, not 0 0 0 1 "
                      "(numbers in column-major order?)", False)
    _boxes(check, size)
    _masks(check, size, class_counts)
    for key, value in dataset.conditions(frame_id).items():
        counts = report.conditions.setdefault(key, {})
        counts[value] = counts.get(value, 0) + 1
    return not check.fatal


def _dataset_problem(report: CheckReport, root: Path, path: Path, reason: str, fatal: bool) -> None:
    shown = path.relative_to(root).as_posix() if path.is_relative_to(root) else str(path)
    report.problems.append(Problem(shown, reason, fatal))


def _class_lists(report: CheckReport, root: Path) -> dict[str, int]:
    """How many values each mask kind may hold, after checking the class name files."""
    mapping_path = root / "semantic" / "label_mapping.txt"
    try:
        report.semantic_classes = formats.read_label_mapping(mapping_path)
    except FormatError as error:
        _dataset_problem(report, root, error.path, f"{error.detail}: the semantic masks cannot be interpreted; "
                         "fix the file, or delete it to use the default order", True)
    unknown = [n for n in report.semantic_classes if n not in SEMANTIC_CLASSES]
    if unknown:
        reason = f"classes {unknown} are not among {SEMANTIC_CLASSES}: read as ignore"
        _dataset_problem(report, root, mapping_path, reason, False)
    if WATER_CLASS not in report.semantic_classes:
        reason = f"no '{WATER_CLASS}' class: the drivable area cannot be learnt from the semantic masks"
        _dataset_problem(report, root, mapping_path, reason, False)
    free_space_names = root / "free_space" / "class_names.txt"
    free_space_classes = 2
    if free_space_names.is_file():
        try:
            free_space_classes = len(formats.read_class_names(free_space_names))
        except FormatError as error:
            _dataset_problem(report, root, error.path, error.detail, False)
        if free_space_classes != 2:
            _dataset_problem(report, root, free_space_names, f"{free_space_classes} classes, expected 2 "
                             "(_background_ and the free water): every non-background value is read as free", False)
    return {"semantic": len(report.semantic_classes), "free_space": max(free_space_classes, 2), "waterline": 2}


def _splits(report: CheckReport, dataset: WaterScenes) -> None:
    seen: dict[str, tuple[str, int]] = {}
    present = set(dataset.ids())
    for name in SPLIT_NAMES:
        path = dataset.root / f"{name}.txt"
        if not path.is_file():
            continue
        lines = formats.read_split_lines(path)
        report.split_lines[name] = len(lines)
        for line_no, frame_id in lines:
            if frame_id not in present and frame_id not in seen:
                reason = f"line {line_no}: frame {frame_id!r} has no image/{frame_id}.jpg"
                _dataset_problem(report, dataset.root, path, reason, False)
            earlier = seen.get(frame_id)
            if earlier is not None and earlier[0] != name:
                _dataset_problem(report, dataset.root, path, f"line {line_no}: frame {frame_id!r} is also in "
                                 f"{earlier[0]}.txt line {earlier[1]} (split leakage)", False)
            seen.setdefault(frame_id, (name, line_no))


def _orphans(report: CheckReport, dataset: WaterScenes) -> None:
    """Files of frames that have no image: never loaded, probably a renaming accident."""
    images = set(dataset.ids())
    for field_name, (folder, suffixes) in FRAME_FOLDERS.items():
        if field_name == "image":
            continue
        stray = sorted(set(list_folder(dataset.root / folder, suffixes)) - images)
        if stray:
            _dataset_problem(report, dataset.root, dataset.root / folder, f"{len(stray)} file(s) of frames without an "
                             f"image, e.g. {stray[0]}{suffixes[0]}: they are never loaded", False)


def check_dataset(root: str | Path, split: str | None = None, *, progress: bool = False) -> CheckReport:
    """Read every file of the dataset (or of one split) and report statistics and problems."""
    root = Path(root)
    report = CheckReport(root=str(root), split=split)
    class_counts = _class_lists(report, root) if (root / "image").is_dir() else {}
    try:
        dataset = WaterScenes(root, semantic_classes=report.semantic_classes)
    except (FileNotFoundError, FormatError) as error:
        where = str(getattr(error, "path", root))
        reason = str(getattr(error, "detail", error)).removeprefix(f"{where}: ")  # the problem line names it once
        report.problems.append(Problem(where, reason, True))
        return report
    info_path = root / "information_list.csv"
    if info_path.is_file():
        rows: list[FormatError] = []
        formats.read_information_list(info_path, problems=rows)
        for error in rows:
            _dataset_problem(report, root, error.path, f"{error.detail}: that frame gets no conditions", False)
    _splits(report, dataset)
    _orphans(report, dataset)
    if split is not None and split not in dataset.splits:
        reason = f"no such split file (present: {', '.join(dataset.splits) or 'none'})"
        _dataset_problem(report, root, root / f"{split}.txt", reason, True)
        return report
    ids = dataset.ids(split)
    radar_counts: dict[str, list[int]] = {name: [] for name in RADAR_FIELDS.values()}
    bar = tqdm(ids, desc="checking frames", unit="frame", file=sys.stderr,
               disable=None if progress and len(ids) >= PROGRESS_MIN_FRAMES else True)
    for frame_id in bar:
        report.frames += 1
        report.usable_frames += _frame(report, dataset, frame_id, class_counts, radar_counts)
    for name, counts in radar_counts.items():
        if counts:
            report.radar_points[name] = {"frames": len(counts), "min": int(np.min(counts)),
                                         "median": float(np.median(counts)), "max": int(np.max(counts))}
    return report


# --- command line ------------------------------------------------------------------------------


def format_report(report: CheckReport) -> str:
    """The summary table, then every problem, then the verdict."""
    rows: list[tuple[str, str]] = [
        ("root", report.root),
        ("split", report.split or "all frames"),
        ("frames", f"{report.frames} ({report.usable_frames} usable, {report.frames - report.usable_frames} unusable)"),
    ]
    if report.split_lines:
        counts = ", ".join(f"{name}.txt {count} lines" for name, count in report.split_lines.items())
        rows.append(("split files", counts))
    rows.append(("boxes", f"{sum(report.boxes_per_class.values())} in all"))
    rows += [(f"  {name}", str(count)) for name, count in report.boxes_per_class.items()]
    rows.append(("radar points/frame", "min / median / max over frames" if report.radar_points else "none read"))
    for name, stats in report.radar_points.items():
        folder = FRAME_FOLDERS[name][0]
        spread = f"{stats['min']} / {stats['median']:g} / {stats['max']}  ({stats['frames']} frames)"
        rows.append((f"  {folder}", spread))
    rows.append(("masks", "present / missing"))
    rows += [(f"  {kind}", f"{c['present']} / {c['missing']}") for kind, c in report.masks.items()]
    rows.append(("semantic classes", " ".join(f"{i}:{n}" for i, n in enumerate(report.semantic_classes))))
    rows.append(("conditions", "" if report.conditions else "none (no information_list.csv)"))
    for key, counts in sorted(report.conditions.items()):
        rows.append((f"  {key}", ", ".join(f"{value} {count}" for value, count in sorted(counts.items()))))
    width = max(len(label) for label, _ in rows) + 2
    lines = [f"{label:<{width}}{value}" for label, value in rows]
    fatal = sum(p.fatal for p in report.problems)
    lines += ["", f"problems: {len(report.problems)} ({fatal} fatal, {len(report.problems) - fatal} warnings)"]
    lines += [f"  {p}" for p in report.problems]
    lines.append("")
    if report.usable:
        lines.append(f"usable: {report.usable_frames} of {report.frames} frames can be loaded")
    else:
        lines.append("NOT USABLE: fix the FATAL problems above (no frame can be loaded, or the dataset is broken)")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    report = check_dataset(args.root, args.split, progress=True)
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        print(format_report(report))
    return 0 if report.usable else 2


def register(subparsers: argparse._SubParsersAction) -> None:
    dataset = subparsers.add_parser(
        "dataset",
        help="check a WaterScenes dataset on disk",
        description="Work with a WaterScenes dataset on disk (layout: image/, radar/, calib/, detection/, "
        "semantic/, free_space/, waterline/, information_list.csv, train/val/test.txt).",
        epilog="Run `usv-train dataset check --help` for the checks.",
    )
    commands = dataset.add_subparsers(dest="dataset_command", metavar="SUBCOMMAND", required=True)
    check = commands.add_parser(
        "check",
        help="read every file of a dataset and list what is wrong",
        description="""\
Read every file of a WaterScenes dataset (or of one split) and print a summary
(frames, boxes per class, radar points per frame, masks present and missing,
conditions) followed by every problem found, with its file and the line or
field at fault.

FATAL problems make a frame unusable: an unreadable image, radar CSV or
calibration; a malformed radar row; a label with an unknown class; a mask that
cannot be read or has the wrong size. Warnings do not: NaN radar values, boxes
past the image edge, split lines naming missing frames, a frame in two splits.""",
        epilog="""\
exit status: 0 when at least one frame is usable, 2 when none is or ROOT is not
a dataset (or its semantic/label_mapping.txt cannot be read).

examples:
  usv-train dataset check /data/WaterScenes
  usv-train dataset check /data/WaterScenes --split val --json > val-check.json""",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    check.add_argument(
        "root", metavar="ROOT", type=Path, help="dataset root: the folder holding image/, radar/, calib/ ..."
    )
    check.add_argument("--split", choices=SPLIT_NAMES, help="check only the frames listed in ROOT/SPLIT.txt")
    check.add_argument("--json", action="store_true", help="print one JSON object on stdout instead of the table")
    check.set_defaults(handler=run)

"""Read a WaterScenes dataset root (docs/reference.md, "WaterScenes on disk") into ``Sample`` records.

The folders are listed once when the dataset is opened, so opening 54,120 frames costs a few
directory scans and no per-frame file probing. Every file-level fault raises ``FormatError``
naming the file; ``usv-train dataset check`` lists them all ahead of training.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge_runtime.waterscenes import formats
from edge_runtime.waterscenes.formats import FormatError
from edge_runtime.waterscenes.schema import SEMANTIC_CLASSES, SEMANTIC_IGNORE, Boxes, RadarPoints, Sample

SPLIT_NAMES = ("train", "val", "test")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")

# FrameFiles field -> (folder under the root, file suffixes)
FRAME_FOLDERS: dict[str, tuple[str, tuple[str, ...]]] = {
    "image": ("image", IMAGE_SUFFIXES),
    "radar": ("radar", (".csv",)),
    "radar_3": ("radar_3_frames", (".csv",)),
    "radar_5": ("radar_5_frames", (".csv",)),
    "calib": ("calib", (".txt",)),
    "yolo": ("detection/yolo", (".txt",)),
    "xml": ("detection/xml", (".xml",)),
    "semantic": ("semantic/SegmentationClass", (".png",)),
    "free_space": ("free_space/SegmentationClassPNG", (".png",)),
    "waterline": ("waterline/SegmentationClass", (".png",)),
}
RADAR_FIELDS = {1: "radar", 3: "radar_3", 5: "radar_5"}
MASK_FIELDS = ("semantic", "free_space", "waterline")


@dataclass
class FrameFiles:
    """Where each file of one frame lives; None where the dataset has none for it."""

    frame_id: str
    image: Path | None = None
    radar: Path | None = None
    radar_3: Path | None = None
    radar_5: Path | None = None
    calib: Path | None = None
    yolo: Path | None = None
    xml: Path | None = None
    semantic: Path | None = None
    free_space: Path | None = None
    waterline: Path | None = None


def list_folder(folder: Path, suffixes: tuple[str, ...]) -> dict[str, Path]:
    """Frame id -> file, for the files of ``folder`` with one of ``suffixes`` (hidden files skipped)."""
    if not folder.is_dir():
        return {}
    found: dict[str, Path] = {}
    with os.scandir(folder) as entries:
        for entry in entries:
            name = entry.name
            suffix = name[name.rfind(".") :].lower() if "." in name else ""
            if name.startswith(".") or suffix not in suffixes or not entry.is_file():
                continue
            frame_id = name[: -len(suffix)]
            # image/00001.jpg wins over a stray image/00001.png: the order of `suffixes`
            if frame_id not in found or suffixes.index(suffix) < suffixes.index(found[frame_id].suffix.lower()):
                found[frame_id] = Path(entry.path)
    return found


def frame_sort_key(frame_id: str) -> tuple[int, float, str]:
    """Numeric ids (5-digit or Unix timestamps) in numeric order, any others after them."""
    try:
        return (0, float(frame_id), frame_id)
    except ValueError:
        return (1, 0.0, frame_id)


def semantic_lookup(file_classes: Sequence[str]) -> np.ndarray:
    """256-entry table from a mask value in ``file_classes`` order to ``SEMANTIC_CLASSES`` order;
    values past the file's classes and names we do not know become ``SEMANTIC_IGNORE``."""
    table = np.full(256, SEMANTIC_IGNORE, np.uint8)
    known = {name: i for i, name in enumerate(SEMANTIC_CLASSES)}
    for value, name in enumerate(file_classes[:256]):
        table[value] = known.get(formats.normalise_class_name(name), SEMANTIC_IGNORE)
    return table


# free_space / waterline: 0 stays 0, ``SEMANTIC_IGNORE`` stays ignore, any other label value is 1
BINARY_LOOKUP = np.ones(256, np.uint8)
BINARY_LOOKUP[0], BINARY_LOOKUP[SEMANTIC_IGNORE] = 0, SEMANTIC_IGNORE


def _canonical_id(frame_id: str) -> str:
    """information_list.csv written by pandas may hold 1 for frame 00001."""
    return str(int(frame_id)) if frame_id.isdigit() else frame_id


class WaterScenes:
    """A WaterScenes dataset on disk: frame ids, splits, conditions and ``Sample`` loading."""

    def __init__(self, root: str | Path, *, semantic_classes: Sequence[str] | None = None) -> None:
        """``semantic_classes`` overrides semantic/label_mapping.txt (the order of the mask values)."""
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(
                f"{self.root}: no such folder (expected a WaterScenes root holding image/, radar/, calib/ ...)"
            )
        if not (self.root / "image").is_dir():
            raise FileNotFoundError(
                f"{self.root}: no image/ folder, so this is not a WaterScenes root; point at the folder "
                "that holds image/, radar/, calib/ and detection/"
            )
        self.semantic_classes: tuple[str, ...] = (
            tuple(semantic_classes) if semantic_classes is not None
            else formats.read_label_mapping(self.root / "semantic" / "label_mapping.txt")
        )
        self._semantic_table = semantic_lookup(self.semantic_classes)
        self._files = {
            field: list_folder(self.root / folder, suffixes) for field, (folder, suffixes) in FRAME_FOLDERS.items()
        }
        self._ids = sorted(self._files["image"], key=frame_sort_key)
        self.splits: dict[str, list[str]] = {
            name: formats.read_split(self.root / f"{name}.txt")
            for name in SPLIT_NAMES
            if (self.root / f"{name}.txt").is_file()
        }
        info_path = self.root / "information_list.csv"
        # a bad row costs that frame its conditions, not the dataset; the dataset check lists it
        info = formats.read_information_list(info_path, problems=[]) if info_path.is_file() else {}
        self._info = {_canonical_id(frame_id): row for frame_id, row in info.items()}

    def __len__(self) -> int:
        return len(self._ids)

    def ids(self, split: str | None = None) -> list[str]:
        """All frame ids in numeric order, or a split's ids in file order (only frames that have an
        image; `usv-train dataset check` reports split lines naming missing frames)."""
        if split is None:
            return list(self._ids)
        if split not in self.splits:
            raise KeyError(
                f"{self.root}: no split {split!r}: {split}.txt is missing "
                f"(splits present: {', '.join(self.splits) or 'none'})"
            )
        present = self._files["image"]
        return [frame_id for frame_id in dict.fromkeys(self.splits[split]) if frame_id in present]

    def files(self, frame_id: str) -> FrameFiles:
        if frame_id not in self._files["image"]:
            raise KeyError(f"{self.root}: no frame {frame_id!r} (image/{frame_id}.jpg is missing)")
        return FrameFiles(frame_id, **{field: found.get(frame_id) for field, found in self._files.items()})

    def conditions(self, frame_id: str) -> dict[str, str]:
        """time / lighting / weather / waterway ... of information_list.csv; empty values left out."""
        row = self._info.get(_canonical_id(frame_id), {})
        return {key: value for key, value in row.items() if value and key != "timestamp"}

    def _required(self, files: FrameFiles, field: str) -> Path:
        path = getattr(files, field)
        if path is None:
            folder, suffixes = FRAME_FOLDERS[field]
            raise FormatError(self.root / folder / f"{files.frame_id}{suffixes[0]}", "file missing")
        return path

    def load_radar(self, frame_id: str, radar_frames: int = 1) -> RadarPoints:
        """The frame's radar points, single (1) or accumulated over 3 or 5 radar frames."""
        if radar_frames not in RADAR_FIELDS:
            raise ValueError(f"radar_frames must be 1, 3 or 5 (the dataset's radar folders), got {radar_frames}")
        return formats.read_radar_csv(self._required(self.files(frame_id), RADAR_FIELDS[radar_frames]))

    def load(
        self, frame_id: str, radar_frames: int = 1, with_image: bool = True,
        masks: Sequence[str] = MASK_FIELDS,
    ) -> Sample:
        """One frame. Boxes from YOLO, their difficult flags from the VOC xml when it lists the same
        classes; the xml alone when there is no YOLO file; no label file at all is no objects.
        Without the image, ``image`` is a read-only zero view of the right size. Only the mask
        kinds named in ``masks`` are decoded (the others are None): decoding full-size masks is
        most of a frame's load time, and training needs one of three."""
        unknown = set(masks) - set(MASK_FIELDS)
        if unknown:
            raise ValueError(f"unknown mask kind(s) {sorted(unknown)}; choose from {MASK_FIELDS}")
        files = self.files(frame_id)
        image_path = self._required(files, "image")
        if with_image:
            image = formats.read_image(image_path)
        else:
            width, height = formats.image_size_of(image_path)
            image = np.broadcast_to(np.zeros((1, 1, 3), np.uint8), (height, width, 3))
        size = (int(image.shape[1]), int(image.shape[0]))
        radar = formats.read_radar_csv(self._required(files, "radar"))
        accumulated = {radar_frames: self.load_radar(frame_id, radar_frames)} if radar_frames != 1 else {}
        boxes = self._boxes(files, size)
        semantic, free_space, waterline = (
            self._mask(getattr(files, field), size, field) if field in masks else None for field in MASK_FIELDS
        )
        return Sample(
            frame_id=frame_id,
            image=image,
            radar=radar,
            calib=formats.read_calib(self._required(files, "calib")),
            boxes=boxes,
            timestamp=self._timestamp(frame_id, radar),
            semantic=semantic,
            free_space=free_space,
            waterline=waterline,
            radar_accumulated=accumulated,
            conditions=self.conditions(frame_id),
        )

    @staticmethod
    def _boxes(files: FrameFiles, size: tuple[int, int]) -> Boxes:
        if files.yolo is None:
            return formats.read_voc_xml(files.xml) if files.xml is not None else Boxes.empty()
        boxes = formats.read_yolo(files.yolo, size)
        if files.xml is not None:  # YOLO has no difficult flag: take it from the same boxes' xml
            try:
                voc = formats.read_voc_xml(files.xml)
            except FormatError:
                return boxes  # the xml is not needed for the boxes; the dataset check reports it
            if np.array_equal(voc.classes, boxes.classes):
                boxes.difficult = voc.difficult
        return boxes

    def _mask(self, path: Path | None, size: tuple[int, int], field: str) -> np.ndarray | None:
        if path is None:
            return None
        values = formats.read_mask(path)
        if (values.shape[1], values.shape[0]) != size:
            raise FormatError(path, f"mask is {values.shape[1]}x{values.shape[0]} but the image is {size[0]}x{size[1]}")
        return (self._semantic_table if field == "semantic" else BINARY_LOOKUP)[values]

    def _timestamp(self, frame_id: str, radar: RadarPoints) -> float:
        """information_list's timestamp, else the newest radar timestamp, else a timestamp id."""
        recorded = _as_float(self._info.get(_canonical_id(frame_id), {}).get("timestamp", ""))
        if recorded is not None:
            return recorded
        finite = radar["timestamp"][np.isfinite(radar["timestamp"])]
        if len(finite):
            return float(finite.max())
        from_id = _as_float(frame_id) if "." in frame_id else None
        return 0.0 if from_id is None else from_id


def _as_float(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None

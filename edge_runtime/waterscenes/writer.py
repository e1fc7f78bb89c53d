"""Write ``Sample`` records as a WaterScenes dataset root, in exactly the layout ``WaterScenes``
reads (docs/reference.md, "WaterScenes on disk"): how the synthetic world becomes a dataset, and how the loader is
tested without the real data."""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np

from edge_runtime.waterscenes import formats
from edge_runtime.waterscenes.reader import FRAME_FOLDERS, SPLIT_NAMES
from edge_runtime.waterscenes.schema import SEMANTIC_CLASSES, SEMANTIC_IGNORE, Sample

CONDITION_COLUMNS = ("time", "lighting", "weather", "waterway")
FREE_SPACE_CLASS_NAMES = ("_background_", "free_space")
ACCUMULATED_FIELDS = {3: "radar_3", 5: "radar_5"}
# A frame id becomes a file name: no separators, no hidden files.
SAFE_FRAME_ID = re.compile(r"[A-Za-z0-9_\-][A-Za-z0-9_.\-]*")


class WaterScenesWriter:
    """Context manager: ``write`` each frame, ``close`` writes the lists (conditions, splits, class
    names). Writing into an existing root adds frames; a frame id written again is replaced."""

    def __init__(
        self, root: str | Path, *, semantic_classes: Sequence[str] = SEMANTIC_CLASSES, jpeg_quality: int = 92
    ) -> None:
        """``semantic_classes``: the order of the values in the written semantic masks (and of
        label_mapping.txt); every name must be one of ``SEMANTIC_CLASSES``."""
        unknown = [name for name in semantic_classes if name not in SEMANTIC_CLASSES]
        if unknown or len(set(semantic_classes)) != len(semantic_classes):
            raise ValueError(
                f"semantic_classes must be distinct names of {SEMANTIC_CLASSES}; got {tuple(semantic_classes)}"
            )
        if not 0 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be 0..100, got {jpeg_quality}")
        self.root = Path(root)
        self.semantic_classes = tuple(semantic_classes)
        existing = formats.read_label_mapping(self.root / "semantic" / "label_mapping.txt")
        if existing != self.semantic_classes and any((self.root / FRAME_FOLDERS["semantic"][0]).glob("*.png")):
            raise ValueError(
                f"{self.root} holds semantic masks written with another semantic class order {existing}: "
                "write into an empty folder, or pass that order as semantic_classes"
            )
        self.jpeg_quality = jpeg_quality
        # SEMANTIC_CLASSES index -> value in the file; classes left out of the file order are ignore
        self._semantic_table = np.full(256, SEMANTIC_IGNORE, np.uint8)
        for value, name in enumerate(self.semantic_classes):
            self._semantic_table[SEMANTIC_CLASSES.index(name)] = value
        # the lists of frames already in the root carry over: a session adds frames to them
        info_path = self.root / "information_list.csv"
        self._conditions = formats.read_information_list(info_path, problems=[]) if info_path.is_file() else {}
        self._splits = {
            name: formats.read_split(path) if (path := self.root / f"{name}.txt").is_file() else []
            for name in SPLIT_NAMES
        }
        self._closed = False
        for folder, _ in FRAME_FOLDERS.values():
            (self.root / folder).mkdir(parents=True, exist_ok=True)

    def __enter__(self) -> "WaterScenesWriter":
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self.close()  # the frames written so far still make a readable dataset

    def _path(self, field: str, frame_id: str) -> Path:
        folder, suffixes = FRAME_FOLDERS[field]
        return self.root / folder / f"{frame_id}{suffixes[0]}"

    def write(self, sample: Sample, split: str | None = None) -> None:
        """All files of one frame; masks that are None are left out (not labelled)."""
        if self._closed:
            raise ValueError(f"{self.root}: writer is closed")
        frame_id = sample.frame_id
        if not SAFE_FRAME_ID.fullmatch(frame_id):
            raise ValueError(f"frame id {frame_id!r} cannot be a file name: use letters, digits, '.', '_', '-'")
        if split is not None and split not in SPLIT_NAMES:
            raise ValueError(f"split must be one of {SPLIT_NAMES} or None, got {split!r}")
        unknown_radar = set(sample.radar_accumulated) - set(ACCUMULATED_FIELDS)
        if unknown_radar:
            raise ValueError(
                f"frame {frame_id}: radar_accumulated keys {sorted(unknown_radar)}: the layout has only 3 and 5"
            )
        size = sample.image_size
        for field in ("semantic", "free_space", "waterline"):
            mask = getattr(sample, field)
            if mask is not None and (mask.ndim != 2 or (mask.shape[1], mask.shape[0]) != size):
                raise ValueError(f"frame {frame_id}: {field} mask has shape {mask.shape}, image is {size[0]}x{size[1]}")

        quality = [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality]
        ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(sample.image), quality)
        if not ok:
            raise ValueError(f"frame {frame_id}: OpenCV cannot encode the image (shape {sample.image.shape})")
        self._path("image", frame_id).write_bytes(jpeg.tobytes())
        formats.write_radar_csv(self._path("radar", frame_id), sample.radar)
        for frames, field in ACCUMULATED_FIELDS.items():
            if frames in sample.radar_accumulated:
                formats.write_radar_csv(self._path(field, frame_id), sample.radar_accumulated[frames])
        formats.write_calib(self._path("calib", frame_id), sample.calib)
        formats.write_yolo(self._path("yolo", frame_id), sample.boxes, size)
        formats.write_voc_xml(self._path("xml", frame_id), sample.boxes, size, f"{frame_id}.jpg")
        if sample.semantic is not None:
            self._write_png(self._path("semantic", frame_id), self._semantic_table[sample.semantic])
        if sample.free_space is not None:
            formats.write_palette_png(self._path("free_space", frame_id), sample.free_space)
        if sample.waterline is not None:
            self._write_png(self._path("waterline", frame_id), sample.waterline)

        self._conditions[frame_id] = {"timestamp": formats.format_number(sample.timestamp), **sample.conditions}
        for members in self._splits.values():
            if frame_id in members:
                members.remove(frame_id)
        if split is not None:
            self._splits[split].append(frame_id)

    @staticmethod
    def _write_png(path: Path, values: np.ndarray) -> None:
        ok, png = cv2.imencode(".png", np.ascontiguousarray(values, np.uint8))
        if not ok:
            raise ValueError(f"{path}: OpenCV cannot encode the mask")
        path.write_bytes(png.tobytes())

    def close(self) -> None:
        """information_list.csv, train/val/test.txt (those with frames), and the class name lists."""
        if self._closed:
            return
        self._closed = True
        extra = sorted({key for row in self._conditions.values() for key in row} - {"timestamp", *CONDITION_COLUMNS})
        formats.write_information_list(
            self.root / "information_list.csv", self._conditions, ["timestamp", *CONDITION_COLUMNS, *extra]
        )
        for name, members in self._splits.items():
            split_file = self.root / f"{name}.txt"
            if members:
                split_file.write_text("".join(f"{m}\n" for m in members), encoding="utf-8")
            else:
                split_file.unlink(missing_ok=True)  # its frames moved to other splits
        (self.root / "semantic" / "label_mapping.txt").write_text(
            "".join(f"{i} {name}\n" for i, name in enumerate(self.semantic_classes)), encoding="utf-8"
        )
        (self.root / "free_space" / "class_names.txt").write_text(
            "\n".join(FREE_SPACE_CLASS_NAMES) + "\n", encoding="utf-8"
        )

"""The training dataset over the WaterScenes data layer: letterboxed RGB image, REVP radar map,
boxes, segmentation target and conditions of one frame, optionally augmented.

All preprocessing is the shared code of ``edge_runtime.preprocess`` (letterbox, REVP), so an
unaugmented item is exactly what the runtime feeds the model; augmentation (augment.py) is
drawn from a generator seeded by (seed, epoch, index) alone, so an item is the same in any
worker, in any order, on any rerun.

Segmentation target rule (values in ``SEMANTIC_CLASSES`` order, 255 = ignore):
- the frame's semantic mask when it has one (values past the class list become ignore);
- else, when it has a free-space mask: free space is ``water``, everything else ignore. Free
  space says where the boat may go, not what the rest is (an object, the shore, sky), so the
  rest must not be taught as background;
- else all ignore: an unlabelled frame trains detection only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from edge_runtime.preprocess.revp import RevpConfig, revp_map
from edge_runtime.waterscenes.formats import FormatError
from edge_runtime.waterscenes.reader import RADAR_FIELDS, WaterScenes
from edge_runtime.waterscenes.schema import SEMANTIC_CLASSES, SEMANTIC_IGNORE, WATER_CLASS, Sample
from training.data.augment import (
    AugmentConfig,
    Photometric,
    clip_boxes,
    mirror_array,
    mirror_boxes,
    mirror_points,
    plain_placement,
    random_placement,
)

IMAGE_PAD_VALUE = 114  # the runtime letterbox's padding grey
_ITEM_STREAM = 7  # last SeedSequence key word: never 0 (trailing zeros are ignored)


def segmentation_target(sample: Sample) -> np.ndarray:
    """(H, W) uint8 in ``SEMANTIC_CLASSES`` order, 255 = ignore; the rule is in the module docstring."""
    width, height = sample.image_size
    if sample.semantic is not None:
        semantic = np.asarray(sample.semantic)
        return np.where(semantic < len(SEMANTIC_CLASSES), semantic, SEMANTIC_IGNORE).astype(np.uint8)
    target = np.full((height, width), SEMANTIC_IGNORE, np.uint8)
    if sample.free_space is not None:
        target[np.asarray(sample.free_space) == 1] = SEMANTIC_CLASSES.index(WATER_CLASS)
    return target


def _check_input_size(input_size: tuple[int, int]) -> tuple[int, int]:
    if len(input_size) != 2 or not all(isinstance(s, (int, np.integer)) and s > 0 for s in input_size):
        raise ValueError(
            f"input_size must be (width, height) in pixels, e.g. (640, 384), got {input_size!r} "
            "(on the command line it is --img-size HxW)"
        )
    return int(input_size[0]), int(input_size[1])


class WaterScenesDataset(Dataset):
    """One split of a WaterScenes root as training items (see ``item`` for the fields).

    ``dataset[i]`` uses the epoch of ``set_epoch``; the loader of ``build_loader`` asks for
    ``dataset[(epoch, i)]`` so every worker knows the epoch without shared state.
    """

    def __init__(
        self,
        root: str | Path,
        split: str,
        input_size: tuple[int, int] = (320, 320),
        radar_frames: int = 1,
        revp: RevpConfig = RevpConfig(),
        augment: AugmentConfig | None = None,
        seed: int = 0,
    ) -> None:
        if radar_frames not in RADAR_FIELDS:
            raise ValueError(f"radar_frames must be 1, 3 or 5 (the dataset's radar folders), got {radar_frames!r}")
        if not (isinstance(seed, (int, np.integer)) and seed >= 0):
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.input_size = _check_input_size(input_size)
        self.scenes = WaterScenes(root)
        self.split = split
        try:
            self.frame_ids = self.scenes.ids(split)
        except KeyError as error:  # a config value, like the rest: ValueError, with the reader's words
            raise ValueError(error.args[0]) from None
        if not self.frame_ids:
            raise ValueError(f"{self.scenes.root}: split {split!r} lists no frame that has an image")
        self.radar_frames = radar_frames
        self.revp = revp
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0
        self._check_radar_files()
        self._photometric = Photometric(augment, self.input_size) if augment and augment.photometric else None

    def _check_radar_files(self) -> None:
        """Fail at construction, not hours into an epoch, when frames lack the radar asked for."""
        fields = {"radar", RADAR_FIELDS[self.radar_frames]}
        missing = [(frame_id, field) for frame_id in self.frame_ids for field in sorted(fields)
                   if getattr(self.scenes.files(frame_id), field) is None]
        if missing:
            shown = ", ".join(f"{frame_id} ({field})" for frame_id, field in missing[:5])
            raise FileNotFoundError(
                f"{self.scenes.root}: {len(missing)} radar files missing for split {self.split!r} with "
                f"radar_frames={self.radar_frames}: {shown}{' ...' if len(missing) > 5 else ''}; run "
                f"`usv-train dataset check {self.scenes.root}`, or train with radar_frames=1"
            )

    def __len__(self) -> int:
        return len(self.frame_ids)

    def set_epoch(self, epoch: int) -> None:
        """The epoch that ``dataset[i]`` augments for (the loader passes its own with each index)."""
        self.epoch = int(epoch)

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any]:
        epoch, index = key if isinstance(key, tuple) else (self.epoch, key)
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} frames of split {self.split!r}")
        return self.item(index % len(self), epoch)

    def _load(self, frame_id: str) -> Sample:
        try:
            sample = self.scenes.load(frame_id, self.radar_frames, masks=("semantic",))
            if sample.semantic is None:  # free space stands in for an absent semantic mask
                sample = self.scenes.load(frame_id, self.radar_frames, masks=("free_space",))
            return sample
        except FormatError as error:  # same error type, with where it came from and how to find all
            raise FormatError(
                error.path,
                f"{error.detail} (frame {frame_id!r} of split {self.split!r}; "
                f"`usv-train dataset check {self.scenes.root}` lists every bad file)",
            ) from None

    def item(self, index: int, epoch: int) -> dict[str, Any]:
        """``image`` uint8 (3, H, W) RGB letterboxed; ``radar`` float32 (4, H, W) REVP map (0 =
        no return); ``boxes`` float32 (N, 4) xyxy input pixels; ``classes`` int64 (N,);
        ``segmentation`` int64 (H, W), 255 = ignore; ``frame_id``; ``conditions``."""
        frame_id = self.frame_ids[index]
        sample = self._load(frame_id)
        points = sample.radar_accumulated[self.radar_frames] if self.radar_frames != 1 else sample.radar
        image, target, boxes, calib = sample.image, segmentation_target(sample), sample.boxes.xyxy, sample.calib
        photometric_seed = None
        if self.augment is None:
            placement = plain_placement(sample.image_size, self.input_size)
            min_box_size = 0.0
        else:
            geometry_seed, photometric_seed = np.random.SeedSequence(
                [self.seed, epoch, index, _ITEM_STREAM]
            ).spawn(2)
            placement = random_placement(
                np.random.default_rng(geometry_seed), sample.image_size, self.input_size, self.augment
            )
            min_box_size = self.augment.min_box_size
        if placement.mirror:
            width = sample.image_size[0]
            image, target = mirror_array(image), mirror_array(target)
            boxes, points, calib = mirror_boxes(boxes, width), mirror_points(points, calib, width), None

        content = placement.content
        rgb = placement.place(content.image(image)[..., ::-1], IMAGE_PAD_VALUE)
        segmentation = placement.place(content.mask(target), SEMANTIC_IGNORE)
        radar = placement.place(revp_map(points, content, self.revp, calib), 0.0, spatial_axis=1)
        visible = placement.visible()
        boxes, classes = clip_boxes(placement.boxes_to(boxes), sample.boxes.classes, visible, min_box_size)
        if self._photometric is not None and photometric_seed is not None:
            x0, y0, x1, y1 = visible
            rgb[y0:y1, x0:x1] = self._photometric(rgb[y0:y1, x0:x1], photometric_seed)

        return {
            "image": torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))),
            "radar": torch.from_numpy(radar),
            "boxes": torch.from_numpy(boxes.reshape(-1, 4)),
            "classes": torch.from_numpy(classes),
            "segmentation": torch.from_numpy(segmentation.astype(np.int64)),
            "frame_id": frame_id,
            "conditions": dict(sample.conditions),
        }

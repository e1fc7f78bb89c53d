"""The paper's adverse-condition subsets (dark = night or nightfall, dim = dim lighting, small =
COCO-small objects; docs/reference.md, "Conditions"): which frames are
dark or dim, read from each frame's ``conditions`` (information_list.csv), and which hold small
objects. A frame without the column is in no subset: an unknown condition is not an adverse one.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np

from edge_runtime.waterscenes.schema import Boxes
from training.evaluation.coco import SMALL_AREA

DARK_TIMES = frozenset({"night", "nightfall"})
DIM_LIGHTING = frozenset({"dim"})


def _value(conditions: Mapping[str, str], key: str) -> str:
    return str(conditions.get(key, "")).strip().lower()


def is_dark(conditions: Mapping[str, str]) -> bool:
    """Night or nightfall (the paper's "dark")."""
    return _value(conditions, "time") in DARK_TIMES


def is_dim(conditions: Mapping[str, str]) -> bool:
    """Dim lighting (the paper's "dim")."""
    return _value(conditions, "lighting") in DIM_LIGHTING


FRAME_CONDITIONS: dict[str, Callable[[Mapping[str, str]], bool]] = {"dark": is_dark, "dim": is_dim}


def frames_where(
    conditions: Sequence[Mapping[str, str]], predicate: Callable[[Mapping[str, str]], bool]
) -> np.ndarray:
    """Indices of the frames whose conditions satisfy ``predicate``."""
    return np.array([i for i, frame in enumerate(conditions) if predicate(frame)], np.int64)


def small_object_mask(boxes: Boxes) -> np.ndarray:
    """COCO "small": box area < 32^2 in the evaluated (input) pixels."""
    wh = np.clip(boxes.xyxy[:, 2:] - boxes.xyxy[:, :2], 0, None)
    return wh[:, 0] * wh[:, 1] < SMALL_AREA


def frames_with_small_objects(ground_truth: Sequence[Boxes]) -> np.ndarray:
    """Indices of the frames holding at least one small object (the subset whose segmentation
    is scored for the paper's small-object object mIoU)."""
    return np.array([i for i, boxes in enumerate(ground_truth) if small_object_mask(boxes).any()], np.int64)

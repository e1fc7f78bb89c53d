"""Test helpers shared across test files (import as ``from helpers import ...``)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

from edge_runtime.waterscenes.schema import SEMANTIC_CLASSES, Sample
from edge_runtime.waterscenes.writer import WaterScenesWriter


def write_root(root: Path, frames: Iterable[tuple[Sample, str]],
               semantic_classes: Sequence[str] = SEMANTIC_CLASSES) -> Path:
    """A WaterScenes root written by the real writer: each (sample, split) in order, the semantic
    masks in the ``semantic_classes`` order."""
    with WaterScenesWriter(root, semantic_classes=semantic_classes) as writer:
        for sample, split in frames:
            writer.write(sample, split)
    return root

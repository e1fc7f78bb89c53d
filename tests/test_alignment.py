"""Camera-radar alignment end to end on the synthetic world: a radar return of a known object,
drawn into the REVP map, lands inside that object's letterboxed box and on its letterboxed mask.

Boxes go through the same coordinate mapping as radar points, so the box check alone cannot see a
radar map that is stretched while the image is letterboxed; the mask is resampled pixel by pixel
like the image, so the mask check does."""

from __future__ import annotations

import numpy as np
import pytest

from edge_runtime.preprocess.letterbox import letterbox_transform
from edge_runtime.preprocess.projection import radar_pixels
from edge_runtime.preprocess.revp import RevpConfig, revp_map
from edge_runtime.waterscenes.schema import DETECTION_CLASSES, SEMANTIC_CLASSES

from edge_runtime.synth.world import SynthConfig, SyntheticWorld


@pytest.mark.parametrize("dst", [(320, 320), (640, 384)])
def test_object_returns_land_inside_their_letterboxed_box(dst: tuple[int, int]) -> None:
    world = SyntheticWorld(SynthConfig(width=640, height=360, seed=3))
    checked = 0
    for i in range(4):
        sample = world.frame(i)
        t = letterbox_transform(sample.image_size, dst)
        boxes = t.boxes_to(sample.boxes.xyxy)
        for k in np.flatnonzero(sample.radar["label"] >= 0):
            point = sample.radar.select(np.array([k]))
            uv = radar_pixels(point, sample.calib)[0]
            width, height = sample.image_size
            if not (np.isfinite(uv).all() and 0 <= uv[0] < width and 0 <= uv[1] < height):
                continue
            lit = np.argwhere(revp_map(point, t, RevpConfig(), sample.calib).any(axis=0))
            assert len(lit) == 1, f"frame {i}: return {k} drew {len(lit)} pixels"
            y, x = lit[0]
            label = int(point["label"][0])
            x1, y1, x2, y2 = boxes[sample.boxes.classes == label].T
            # the pixel square [x, x + 1) x [y, y + 1) overlaps one of the boxes of the object's class
            overlaps = (x + 1 > x1) & (x < x2) & (y + 1 > y1) & (y < y2)
            assert overlaps.any(), f"frame {i}: return {k} of class {label} at pixel ({x}, {y}) is in no box of it"
            checked += 1
    assert checked > 0, "the synthetic world produced no object returns inside the image"


def test_object_returns_land_on_their_class_in_the_letterboxed_mask() -> None:
    world = SyntheticWorld(SynthConfig(width=640, height=360, seed=5))
    hits, total = 0, 0
    for i in range(4):
        sample = world.frame(i)
        if sample.semantic is None:
            continue
        t = letterbox_transform(sample.image_size, (320, 320))
        mask = np.pad(t.mask(sample.semantic), 1, constant_values=255)  # pad: 3x3 windows at the edge
        for k in np.flatnonzero(sample.radar["label"] >= 0):
            point = sample.radar.select(np.array([k]))
            lit = np.argwhere(revp_map(point, t, RevpConfig(), sample.calib).any(axis=0))
            if not len(lit):
                continue  # outside the image
            y, x = lit[0]
            semantic_class = SEMANTIC_CLASSES.index(DETECTION_CLASSES[int(point["label"][0])])
            total += 1
            hits += bool((mask[y : y + 3, x : x + 3] == semantic_class).any())
    assert total >= 20, f"only {total} object returns with semantic masks: the check would prove nothing"
    # occlusion may put a return of a far object on a nearer one: most, not all, must hit
    assert hits >= 0.8 * total, f"only {hits} of {total} object returns lie on their class in the mask"

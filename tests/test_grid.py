"""The drivable grid on the synthetic world: water ahead free, a known boat occupied, what the
camera cannot see unknown; radar alone marks returns above the water; the precomputed lookup
agrees with a plain per-cell evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_fusion import BOATS, CONFIG, GEOMETRY, W, H, boats_scene

from edge_runtime.interfaces.messages import FREE, OCCUPIED, UNKNOWN, TimeStamp, decode_grid, encode_grid
from edge_runtime.perception.fusion import RadarScene, fuse
from edge_runtime.perception.grid import GridLookup, GridSpec, mark_detections, mark_radar, unknown_cells
from edge_runtime.preprocess.letterbox import letterbox_transform
from edge_runtime.waterscenes.schema import DETECTION_CLASSES, SEMANTIC_CLASSES

WATER = SEMANTIC_CLASSES.index("water")
SPEC = GridSpec()
TRANSFORM = letterbox_transform((W, H), (320, 320))


@pytest.fixture(scope="module")
def world():
    scene, rendered, radar = boats_scene()
    lookup = GridLookup(SPEC, GEOMETRY, TRANSFORM)
    seg = TRANSFORM.mask(rendered.semantic())  # the true segmentation, as a perfect model would give
    return scene, rendered, radar, lookup, seg


def _body(instance: int) -> tuple[float, float]:
    x_right, z_forward = BOATS[instance]
    return z_forward, x_right


def test_camera_grid_free_water_occupied_boat_unknown_outside_the_view(world) -> None:
    _, _, _, lookup, seg = world
    grid = SPEC.message(1, TimeStamp(0, 0), lookup.camera_cells(seg, WATER))
    assert (grid.rows, grid.cols, grid.cell_m) == (200, 200, 0.5)
    assert grid.cell_at(8.0, -2.0) == FREE  # open water straight ahead, short of the nearest boat
    assert grid.cell_at(20.0, -8.0) == FREE  # left of the nearest boat, short of the next
    assert grid.cell_at(30.0, 0.0) == OCCUPIED  # water hidden behind the nearest boat is not called free
    for instance in BOATS:
        x, y = _body(instance)
        assert grid.cell_at(x, y) == OCCUPIED, instance  # the hull hides the water at the boat's centre
    half_fov = math.degrees(math.atan(W / 2 / GEOMETRY.focal_px))
    assert grid.cell_at(10.0, 10.0 * math.tan(math.radians(half_fov + 8))) == UNKNOWN  # right of the view
    assert grid.cell_at(10.0, -10.0 * math.tan(math.radians(half_fov + 8))) == UNKNOWN  # left of it
    assert grid.cell_at(1.0, 0.0) == UNKNOWN  # under the bow, below the image's bottom row
    counts = grid.counts()
    assert counts["free"] > 5000 and counts["unknown"] > 10000
    assert decode_grid(encode_grid(grid)).counts() == counts


def test_lookup_agrees_with_a_per_cell_evaluation(world) -> None:
    _, _, _, _, seg = world
    spec = GridSpec(cell_m=2.0, ahead_m=60.0, side_m=30.0, samples=2)
    fast = GridLookup(spec, GEOMETRY, TRANSFORM).camera_cells(seg, WATER)
    slow = np.zeros_like(fast)
    for r in range(spec.rows):
        for c in range(spec.cols):
            seen = []
            for dx in (0.25, 0.75):
                for dy in (0.25, 0.75):
                    u, v = GEOMETRY.body_to_pixels((r + dx) * 2.0, -30.0 + (c + dy) * 2.0)
                    if 0 <= u < W and 0 <= v < H:
                        px, py = TRANSFORM.points_to(np.array([[u, v]]))[0]
                        seen.append(seg[int(py), int(px)] == WATER)
            slow[r, c] = UNKNOWN if not seen else (FREE if all(seen) else OCCUPIED)
    np.testing.assert_array_equal(fast, slow)


def test_camera_lost_radar_alone_marks_returns_above_water(world) -> None:
    _, _, radar, _, _ = world
    cells = unknown_cells(SPEC)
    scene = RadarScene.build(radar, GEOMETRY, CONFIG)
    marked = mark_radar(cells, SPEC, scene)
    grid = SPEC.message(2, TimeStamp(0, 0), cells)
    assert marked > 0 and grid.counts()["free"] == 0  # radar never claims water is free
    for instance in BOATS:
        x, y = _body(instance)
        near = [grid.cell_at(x + dx, y + dy) for dx in np.arange(-2, 2.1, 0.5) for dy in np.arange(-3, 3.1, 0.5)]
        assert OCCUPIED in near, instance
    assert grid.counts()["unknown"] > 0.97 * SPEC.rows * SPEC.cols  # the rest stays unknown
    # a lone return above the water is noise; two side by side are an obstacle
    lone = unknown_cells(SPEC)
    points = RadarScene(np.full((3, 2), np.nan), np.array([[20.0, 5.0, -1.0], [60.0, -8.0, -1.0], [60.2, -8.1, -1.5]]),
                        np.zeros(3), np.zeros(3), np.ones(3, bool))
    assert mark_radar(lone, SPEC, points) == 2  # the pair straddles two cells, each supported by the other
    assert lone[120, 84] == OCCUPIED and lone[120, 83] == OCCUPIED and lone[40, 110] == UNKNOWN


def test_detections_occupy_their_cells(world) -> None:
    _, rendered, radar, lookup, _ = world
    boxes = rendered.instance_boxes()
    ids = sorted(boxes)
    dets = fuse(np.array([boxes[i] for i in ids]), np.ones(len(ids)), np.full(len(ids), 4), DETECTION_CLASSES,
                RadarScene.build(radar, GEOMETRY, CONFIG), GEOMETRY, CONFIG)
    cells = unknown_cells(SPEC)
    assert mark_detections(cells, SPEC, GEOMETRY, dets) == len(ids)
    grid = SPEC.message(3, TimeStamp(0, 0), cells)
    for det in dets:
        assert grid.cell_at(*det.position_body_m) == OCCUPIED
    # a boat about 4 m wide at 15 m covers several cells across
    x, y = dets[ids.index(2)].position_body_m
    assert sum(grid.cell_at(x, y + dy) == OCCUPIED for dy in np.arange(-1.5, 1.6, 0.5)) >= 5

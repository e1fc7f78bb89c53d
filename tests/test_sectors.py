"""OBSTACLE_DISTANCE sector logic on hand-made grids: the code that decides whether water is clear."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from edge_runtime.mavlink.sectors import (
    MAX_SECTORS, UINT16_MAX, SectorLayout, SectorMapper, detection_positions, is_fresh,
)
from edge_runtime.interfaces.messages import FREE, OCCUPIED, UNKNOWN, Detection, GridMsg, TimeStamp

CELL = 0.5
LAYOUT = SectorLayout(hfov_deg=90.0, yaw_deg=0.0, sectors=72, min_distance_m=0.0, max_distance_m=40.0)
CLEAR = LAYOUT.max_distance_cm + 1


def make_grid(fill: int, ahead: float = 50.0, side: float = 50.0) -> GridMsg:
    rows, cols = round(ahead / CELL), round(2 * side / CELL)
    return GridMsg(0, TimeStamp(0, 0), CELL, 0.0, ahead, -side, side, np.full((rows, cols), fill, np.uint8))


def set_cell(grid: GridMsg, x: float, y: float, value: int) -> None:
    grid.cells[math.floor((x - grid.x_min) / CELL), math.floor((y - grid.y_min) / CELL)] = value


def polar(range_m: float, bearing_deg: float) -> tuple[float, float]:
    b = math.radians(bearing_deg)
    return range_m * math.cos(b), range_m * math.sin(b)


def sector_centre(layout: SectorLayout, j: int) -> float:
    """Where ArduPilot places reading j."""
    return j * layout.increment_deg + layout.angle_offset_deg


def test_layout_fields_spread_over_the_field_of_view() -> None:
    layout = SectorLayout(hfov_deg=108.0, yaw_deg=10.0, sectors=72, max_distance_m=80.0)
    assert layout.increment_deg == pytest.approx(1.5)
    assert layout.angle_offset_deg == pytest.approx(10.0 - 54.0 + 0.75)
    assert sector_centre(layout, 71) + layout.increment_deg / 2 == pytest.approx(10.0 + 54.0)
    assert layout.max_distance_cm == 8000 and layout.min_distance_cm == 1


def test_all_free_water_reads_clear_in_every_sector_and_unused_entries_unknown() -> None:
    layout = SectorLayout(hfov_deg=90.0, sectors=36, max_distance_m=40.0)
    reading = SectorMapper(layout).reading(make_grid(FREE))
    assert reading.distances_cm.dtype == np.uint16 and reading.distances_cm.shape == (MAX_SECTORS,)
    assert (reading.distances_cm[:36] == layout.max_distance_cm + 1).all()
    assert (reading.distances_cm[36:] == UINT16_MAX).all()


def test_nothing_seen_is_unknown_never_clear() -> None:
    reading = SectorMapper(LAYOUT).reading(make_grid(UNKNOWN))
    assert (reading.distances_cm == UINT16_MAX).all()


@pytest.mark.parametrize("range_m,bearing_deg", [(12.0, 0.0), (25.0, 20.0), (7.5, -37.0), (38.0, 44.0)])
def test_an_occupied_cell_appears_in_its_sector_at_its_distance(range_m: float, bearing_deg: float) -> None:
    grid = make_grid(FREE)
    set_cell(grid, *polar(range_m, bearing_deg), OCCUPIED)
    reading = SectorMapper(LAYOUT).reading(grid)
    hit = np.flatnonzero(reading.distances_cm[:72] <= LAYOUT.max_distance_cm)
    # the sectors the cell's corners span (a near cell covers several narrow sectors), +-1 at the edges
    x, y = polar(range_m, bearing_deg)
    x0, y0 = math.floor(x / CELL) * CELL, math.floor(y / CELL) * CELL
    corners = [math.degrees(math.atan2(cy, cx)) for cx in (x0, x0 + CELL) for cy in (y0, y0 + CELL)]
    spanned = LAYOUT.sector_of(np.array([min(corners), max(corners)]))
    assert int(LAYOUT.sector_of(np.array([bearing_deg]))[0]) in hit
    assert hit.min() >= spanned[0] - 1 and hit.max() <= spanned[1] + 1, (hit, spanned)
    # conservative: never farther than the cell's far corner, never nearer than its near corner
    assert (reading.distances_cm[hit] / 100.0 <= range_m + CELL * math.sqrt(2)).all()
    assert (reading.distances_cm[hit] / 100.0 >= range_m - CELL * math.sqrt(2)).all()
    others = np.setdiff1d(np.arange(72), hit)
    assert (reading.distances_cm[others] == CLEAR).all()


def test_the_nearest_of_several_obstacles_in_a_sector_wins() -> None:
    grid = make_grid(FREE)
    set_cell(grid, *polar(30.0, 0.6), OCCUPIED)
    set_cell(grid, *polar(10.0, 0.6), OCCUPIED)
    reading = SectorMapper(LAYOUT).reading(grid)
    assert abs(int(reading.distances_cm[36]) - 1000) <= 100 * CELL * math.sqrt(2)


def test_one_unseen_cell_makes_its_sector_unknown_not_clear() -> None:
    grid = make_grid(FREE)
    set_cell(grid, *polar(20.0, 10.6), UNKNOWN)
    reading = SectorMapper(LAYOUT).reading(grid)
    unknown = np.flatnonzero(reading.distances_cm[:72] == UINT16_MAX)
    expected = int(LAYOUT.sector_of(np.array([10.6]))[0])
    assert expected in unknown and len(unknown) <= 3
    assert (np.delete(reading.distances_cm[:72], unknown) == CLEAR).all()


def test_an_obstacle_behind_unseen_water_is_still_reported() -> None:
    grid = make_grid(FREE)
    set_cell(grid, *polar(8.0, 0.6), UNKNOWN)
    set_cell(grid, *polar(20.0, 0.6), OCCUPIED)
    reading = SectorMapper(LAYOUT).reading(grid)
    assert 1900 <= reading.distances_cm[36] <= 2000


def test_a_grid_that_ends_short_of_max_range_is_never_clear() -> None:
    reading = SectorMapper(LAYOUT).reading(make_grid(FREE, ahead=20.0))  # 40 m at 45 degrees is 28 m ahead
    assert (reading.distances_cm == UINT16_MAX).all()


def test_sectors_whose_rays_leave_the_grid_sideways_are_unknown() -> None:
    # 40 m at +-45 degrees reaches y = 28.3 m: a grid 20 m to each side covers only the middle
    reading = SectorMapper(LAYOUT).reading(make_grid(FREE, side=20.0))
    limit = math.degrees(math.asin(20.0 / 40.0))
    for j in range(72):
        left, right = LAYOUT.start_deg + j * LAYOUT.increment_deg, LAYOUT.start_deg + (j + 1) * LAYOUT.increment_deg
        if max(abs(left), abs(right)) >= limit + 0.1:
            assert reading.distances_cm[j] == UINT16_MAX, j
        elif max(abs(left), abs(right)) <= limit - 1.0:
            assert reading.distances_cm[j] == CLEAR, j


def test_the_blind_zone_is_neither_an_obstacle_nor_a_reason_for_unknown() -> None:
    layout = SectorLayout(hfov_deg=90.0, sectors=72, min_distance_m=3.0, max_distance_m=40.0)
    grid = make_grid(FREE)
    grid.cells[:3, :] = UNKNOWN  # the first 1.5 m below the bow are not visible
    set_cell(grid, *polar(1.2, 0.6), OCCUPIED)  # the vessel's own bow
    reading = SectorMapper(layout).reading(grid)
    assert (reading.distances_cm[:72] == layout.max_distance_cm + 1).all()
    assert reading.min_distance_cm == 300


def test_detections_and_radar_points_land_in_their_sector() -> None:
    mapper = SectorMapper(LAYOUT)
    points = np.array([polar(25.0, 20.3), polar(15.0, -30.2), polar(60.0, 0.0), polar(10.0, 80.0), [np.nan, 1.0]])
    reading = mapper.reading(None, points)
    right, left = (int(s) for s in LAYOUT.sector_of(np.array([20.3, -30.2])))
    assert reading.distances_cm[right] == 2500 and reading.distances_cm[left] == 1500
    # beyond max range, outside the fan, NaN: ignored; without a grid nothing else is observed
    others = np.setdiff1d(np.arange(72), [right, left])
    assert (reading.distances_cm[others] == UINT16_MAX).all()


def test_points_nearer_than_the_blind_zone_read_min_distance_and_beat_the_grid() -> None:
    layout = SectorLayout(hfov_deg=90.0, sectors=72, min_distance_m=3.0, max_distance_m=40.0)
    grid = make_grid(FREE)
    set_cell(grid, *polar(20.0, 0.6), OCCUPIED)
    reading = SectorMapper(layout).reading(grid, np.array([polar(1.5, 0.6)]))
    assert reading.distances_cm[36] == 300


def test_a_mounting_yaw_turns_the_fan_and_wraps_behind_the_vessel() -> None:
    stern = SectorLayout(hfov_deg=90.0, yaw_deg=180.0, sectors=72, max_distance_m=40.0)
    sector = stern.sector_of(np.array([-170.0, 170.0, 180.0, 0.0, 90.0]))
    assert sector[3] == -1 and sector[4] == -1
    assert sector[0] > 36 > sector[1] and sector[2] == 36
    reading = SectorMapper(stern).reading(None, np.array([polar(12.0, -170.0)]))
    assert reading.distances_cm[sector[0]] == 1200
    assert sector_centre(stern, int(sector[0])) % 360 == pytest.approx(190.0, abs=stern.increment_deg / 2)


def test_the_reading_centre_convention_places_obstacles_where_ardupilot_will() -> None:
    mapper = SectorMapper(LAYOUT)
    for j in (0, 17, 36, 71):
        reading = mapper.reading(None, np.array([polar(20.0, sector_centre(LAYOUT, j))]))
        assert np.flatnonzero(reading.distances_cm < UINT16_MAX).tolist() == [j]


def test_random_grids_never_report_clear_through_anything_but_free_water() -> None:
    """Safety invariants on many random grids, checked by an independent fine ray march:
    a sector reported clear has only free cells along each of five rays across it; a sector whose
    rays meet an occupied cell reports a distance no farther than that cell."""
    rng = np.random.default_rng(7)
    mapper = SectorMapper(LAYOUT)
    steps = np.arange(0.0, LAYOUT.max_distance_m, 0.05)
    for trial in range(60):
        grid = make_grid(FREE)
        n_bad = int(rng.integers(1, 40))
        rows = rng.integers(0, grid.rows, n_bad)
        cols = rng.integers(0, grid.cols, n_bad)
        grid.cells[rows, cols] = rng.choice([UNKNOWN, OCCUPIED], n_bad)
        reading = mapper.reading(grid)
        for j, fraction in itertools.product(range(72), (-0.49, -0.25, 0.0, 0.25, 0.49)):
            bearing = math.radians(sector_centre(LAYOUT, j) + fraction * LAYOUT.increment_deg)
            row = np.floor(steps * math.cos(bearing) / CELL).astype(int)
            col = np.floor((steps * math.sin(bearing) - grid.y_min) / CELL).astype(int)
            along = grid.cells[row, col]
            value = int(reading.distances_cm[j])
            if value == CLEAR:
                assert (along == FREE).all(), (trial, j)
            if (along == OCCUPIED).any():
                first = steps[np.argmax(along == OCCUPIED)]
                assert value <= first * 100 + 1, (trial, j, value, first)


def test_detection_positions_are_the_body_positions_of_ranged_detections() -> None:
    ranged = Detection(1, "buoy", 0.9, (0, 0, 1, 1), 10.2, -11.3, None, None, (10.0, -2.0), "water_plane")
    unranged = Detection(3, "ship", 0.8, (0, 0, 1, 1))
    points = detection_positions([ranged, unranged])
    assert points.tolist() == [[10.0, -2.0]]
    assert detection_positions([]).shape == (0, 2)


def test_staleness_counts_from_capture() -> None:
    capture = 1_000_000_000
    assert is_fresh(capture, capture + 300_000_000, 300.0)
    assert not is_fresh(capture, capture + 300_000_001, 300.0)


@pytest.mark.parametrize(
    "kwargs,words",
    [
        ({"hfov_deg": 90.0, "sectors": 0}, "sectors"),
        ({"hfov_deg": 90.0, "sectors": 73}, "sectors"),
        ({"hfov_deg": 0.0}, "hfov_deg"),
        ({"hfov_deg": 90.0, "min_distance_m": 50.0, "max_distance_m": 40.0}, "min_distance_m"),
        ({"hfov_deg": 90.0, "max_distance_m": 700.0}, "at most 655.33 m"),
    ],
)
def test_bad_layouts_are_refused_with_the_field_named(kwargs: dict, words: str) -> None:
    with pytest.raises(ValueError, match=words):
        SectorLayout(**kwargs)

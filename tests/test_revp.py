"""REVP map: pixel-aligned with the letterboxed image, empty stays 0, defined collisions, counted drops."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from edge_runtime.preprocess.letterbox import letterbox_transform
from edge_runtime.preprocess.revp import (
    AGE_COLUMN,
    REVP_CHANNELS,
    RevpConfig,
    accumulate,
    revp_map,
    revp_map_with_counts,
)
from edge_runtime.waterscenes.schema import Calibration, RadarPoints

T_320 = letterbox_transform((1920, 1080), (320, 320))  # scale 1/6, content rows 70..249


def _points(n: int, seed: int = 0, **overrides: np.ndarray) -> RadarPoints:
    rng = np.random.default_rng(seed)
    columns = {
        "timestamp": np.zeros(n),
        "range": rng.uniform(1, 150, n),
        "elevation": rng.uniform(-20, 20, n),
        "doppler": rng.uniform(-10, 10, n),
        "power": rng.uniform(0, 70, n),
        "u": rng.uniform(0, 1920, n),
        "v": rng.uniform(0, 1080, n),
    }
    columns.update(overrides)
    return RadarPoints.from_columns(**columns)


def _one(u: float, v: float, rng: float = 10.0, elevation: float = 0.0, doppler: float = 0.0,
         power: float = 30.0) -> RadarPoints:
    return RadarPoints.from_columns(
        timestamp=np.zeros(1), range=np.array([rng]), elevation=np.array([elevation]),
        doppler=np.array([doppler]), power=np.array([power]), u=np.array([u]), v=np.array([v]),
    )


def _expected_pixels(points: RadarPoints, t=T_320) -> set[tuple[int, int]]:
    dst = t.points_to(np.stack([points["u"], points["v"]], axis=1))
    return {(int(y), int(x)) for x, y in np.floor(dst)}


def test_empty_pixels_exactly_zero_and_filled_pixels_nonzero_in_every_channel() -> None:
    points = _points(1500)
    revp, counts = revp_map_with_counts(points, T_320, RevpConfig())
    assert revp.shape == (4, 320, 320) and revp.dtype == np.float32
    assert counts.placed == 1500 and counts.nonfinite == 0 and counts.outside == 0
    filled = revp.any(axis=0)
    assert set(zip(*np.nonzero(filled))) == _expected_pixels(points)
    assert (revp[:, filled] >= RevpConfig().floor).all()  # no channel of a return is 0
    assert (revp[:, ~filled] == 0).all()
    assert not revp[:, :70].any() and not revp[:, 250:].any()  # padding


def test_known_point_lands_at_the_letterboxed_pixel_with_normalised_values() -> None:
    config = RevpConfig(range_max_m=120, elevation_limit_deg=30, velocity_limit_mps=20,
                        power_min_db=0, power_max_db=60, floor=0.05)
    # u, v = 963, 545 -> 160.5, 70 + 90.83 -> pixel (x 160, y 160)
    revp = revp_map(_one(963.0, 545.0, rng=60.0, elevation=15.0, doppler=-30.0, power=6.0), T_320, config)
    assert list(zip(*np.nonzero(revp.any(axis=0)))) == [(160, 160)]
    expected = {
        "range": 0.05 + 0.95 * 0.5,
        "elevation": 0.05 + 0.95 * 0.75,
        "velocity": 0.05,  # -30 m/s is past the limit: saturates at the floor, still non-zero
        "power": 0.05 + 0.95 * 0.1,
    }
    np.testing.assert_allclose(revp[:, 160, 160], [expected[c] for c in REVP_CHANNELS], rtol=1e-6)


def test_a_stationary_return_at_zero_elevation_and_the_weakest_power_is_still_visible() -> None:
    config = RevpConfig()
    revp = revp_map(_one(100.0, 100.0, rng=0.0, elevation=0.0, doppler=0.0, power=-40.0), T_320, config)
    value = revp[:, int(100 / 6) + 70, int(100 / 6)]
    assert (value >= config.floor).all()
    np.testing.assert_allclose(value, [config.floor, 0.525, 0.525, config.floor], rtol=1e-6)


def _two_at_one_pixel(first: dict, second: dict) -> RadarPoints:
    """Two returns 2 source pixels apart: both fall in destination pixel (10, 80)."""
    a, b = _one(61.0, 61.0, **first), _one(63.0, 63.0, **second)
    return RadarPoints.concat([a, b])


@pytest.mark.parametrize(
    ("collision", "near", "far", "winner"),
    [
        ("nearest", dict(rng=5.0, power=10.0), dict(rng=50.0, power=60.0), 0),
        ("strongest", dict(rng=5.0, power=10.0), dict(rng=50.0, power=60.0), 1),
        ("nearest", dict(rng=20.0, power=10.0), dict(rng=20.0, power=40.0), 1),  # tie: power decides
        ("nearest", dict(rng=20.0, power=40.0, elevation=5.0), dict(rng=20.0, power=40.0, elevation=-5.0), 1),
    ],
)
def test_collision_rule_independent_of_input_order(collision: str, near: dict, far: dict, winner: int) -> None:
    config = RevpConfig(collision=collision)
    pair = _two_at_one_pixel(near, far)
    forward = revp_map(pair, T_320, config)
    backward = revp_map(pair.select(np.array([1, 0])), T_320, config)
    np.testing.assert_array_equal(forward, backward)
    assert np.count_nonzero(forward.any(axis=0)) == 1
    expected = revp_map(pair.select(np.array([winner])), T_320, config)
    np.testing.assert_array_equal(forward, expected)


@pytest.mark.parametrize("radius", [0, 1, 2])
def test_map_does_not_depend_on_point_order(radius: int) -> None:
    points = _points(3000, seed=3, u=np.random.default_rng(3).uniform(0, 300, 3000))  # crowded
    config = RevpConfig(splat_radius=radius)
    shuffled = points.select(np.random.default_rng(4).permutation(len(points)))
    np.testing.assert_array_equal(revp_map(points, T_320, config), revp_map(shuffled, T_320, config))


def test_splat_square_clipped_to_the_image_content() -> None:
    config = RevpConfig(splat_radius=1)
    revp = revp_map(_one(600.0, 600.0), T_320, config)
    y, x = 70 + 100, 100
    filled = revp.any(axis=0)
    assert set(zip(*np.nonzero(filled))) == {(y + dy, x + dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)}
    assert (revp[:, y - 1 : y + 2, x - 1 : x + 2] == revp[:, y : y + 1, x : x + 1]).all()
    # at the top-left image corner the square would reach into the padding and past column 0
    corner = revp_map(_one(0.5, 0.5), T_320, config).any(axis=0)
    assert set(zip(*np.nonzero(corner))) == {(70, 0), (70, 1), (71, 0), (71, 1)}
    # on the left and right edges a square must not wrap round to the other side of the map
    sides = revp_map(RadarPoints.concat([_one(0.5, 600.0), _one(1919.9, 600.0)]), T_320, config).any(axis=0)
    assert set(zip(*np.nonzero(sides))) == {(y, x) for y in (169, 170, 171) for x in (0, 1, 318, 319)}


def test_overlapping_splats_follow_the_collision_rule() -> None:
    config = RevpConfig(splat_radius=1)
    near, far = _one(600.0, 600.0, rng=5.0), _one(612.0, 600.0, rng=80.0)  # centres 2 pixels apart
    revp = revp_map(RadarPoints.concat([far, near]), T_320, config)
    near_value, far_value = config.normalise([[5.0, 0, 0, 30]])[:, 0], config.normalise([[80.0, 0, 0, 30]])[:, 0]
    np.testing.assert_allclose(revp[:, 170, 101], near_value)  # shared column: the near return
    np.testing.assert_allclose(revp[:, 170, 103], far_value)


def test_nonfinite_points_dropped_and_counted() -> None:
    good = _points(20, seed=5)
    bad = RadarPoints.concat([
        _one(100.0, 100.0, rng=np.nan),
        _one(200.0, 200.0, power=np.inf),
        _one(np.nan, 300.0),  # no u, v and no calibration to project it
        _one(400.0, 400.0, doppler=-np.inf),
    ])
    revp, counts = revp_map_with_counts(RadarPoints.concat([bad, good]), T_320, RevpConfig())
    assert (counts.total, counts.nonfinite, counts.outside, counts.placed) == (24, 4, 0, 20)
    np.testing.assert_array_equal(revp, revp_map(good, T_320, RevpConfig()))
    assert np.isfinite(revp).all()


def test_points_outside_the_image_ignored_never_drawn_into_padding() -> None:
    outside = RadarPoints.concat([
        _one(-0.01, 500.0), _one(1920.0, 500.0), _one(500.0, -3.0), _one(500.0, 1080.0), _one(5000.0, 1e6),
    ])
    revp, counts = revp_map_with_counts(outside, T_320, RevpConfig(splat_radius=2))
    assert (counts.outside, counts.placed, counts.nonfinite) == (5, 0, 0)
    assert not revp.any()
    edge = revp_map(_one(1919.999, 1079.999), T_320, RevpConfig())
    assert list(zip(*np.nonzero(edge.any(axis=0)))) == [(249, 319)]  # the last content pixel


def _pinhole() -> Calibration:
    f, cx, cy = 1000.0, 960.0, 540.0
    return Calibration(np.eye(4), np.array([[f, 0, cx, 0], [0, f, cy, 0], [0, 0, 1, 0]]))


def test_points_without_uv_are_projected_through_the_calibration() -> None:
    calib = _pinhole()
    xyz = np.array([[0.0, 0.0, 10.0], [2.0, 1.0, 20.0], [0.0, 0.0, -5.0]])  # the last is behind the camera
    points = RadarPoints.from_columns(
        timestamp=np.zeros(3), range=np.linalg.norm(xyz, axis=1), elevation=np.zeros(3), doppler=np.zeros(3),
        power=np.full(3, 30.0), x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2],
    )  # u, v are NaN, as for live radar
    revp, counts = revp_map_with_counts(points, T_320, RevpConfig(), calib)
    assert (counts.placed, counts.outside, counts.nonfinite) == (2, 1, 0)
    # (960, 540) -> (160, 160); (960 + 100, 540 + 50) -> (176.67, 168.33)
    assert set(zip(*np.nonzero(revp.any(axis=0)))) == {(160, 160), (168, 176)}
    without_calib = revp_map_with_counts(points, T_320, RevpConfig())[1]
    assert (without_calib.nonfinite, without_calib.placed) == (3, 0)


def test_csv_uv_preferred_over_projection() -> None:
    point = _one(0.0, 0.0)
    point.data[0, point.columns.index("z")] = 10.0
    point.data[0, [point.columns.index("x"), point.columns.index("y")]] = 0.0
    revp = revp_map(point, T_320, RevpConfig(), _pinhole())
    assert list(zip(*np.nonzero(revp.any(axis=0)))) == [(70, 0)]


def test_accumulate_keeps_order_adds_age_and_drops_old_points() -> None:
    frames = [_points(3, seed=s, timestamp=np.full(3, t)) for s, t in enumerate([10.0, 10.1, 10.2])]
    cloud = accumulate(frames)
    assert len(cloud) == 9 and cloud.columns[-1] == AGE_COLUMN
    np.testing.assert_array_equal(cloud["range"], np.concatenate([f["range"] for f in frames]))
    np.testing.assert_allclose(cloud[AGE_COLUMN], np.repeat([0.2, 0.1, 0.0], 3), atol=1e-9)
    recent = accumulate(frames, max_age_s=0.15)
    np.testing.assert_array_equal(recent["range"], np.concatenate([f["range"] for f in frames[1:]]))
    again = accumulate([cloud, frames[-1]])  # an accumulated cloud can be accumulated again
    assert again.columns.count(AGE_COLUMN) == 1 and len(again) == 12
    revp = revp_map(cloud, T_320, RevpConfig())
    assert set(zip(*np.nonzero(revp.any(axis=0)))) == _expected_pixels(cloud)


def test_accumulate_rejects_newest_first_and_handles_missing_timestamps() -> None:
    old, new = _points(2, seed=1, timestamp=np.full(2, 5.0)), _points(2, seed=2, timestamp=np.full(2, 6.0))
    with pytest.raises(ValueError, match="oldest first"):
        accumulate([new, old])
    unstamped = _points(2, seed=3, timestamp=np.full(2, np.nan))
    # an older frame of unknown age cannot be shown fresh: dropped under max_age_s; the newest is kept
    assert len(accumulate([unstamped, new], max_age_s=1.0)) == 2
    latest = accumulate([old, unstamped], max_age_s=10.0)
    assert len(latest) == 4 and (latest[AGE_COLUMN][2:] == 0).all()
    assert len(accumulate([])) == 0
    with pytest.raises(ValueError, match="max_age_s"):
        accumulate([old], max_age_s=-1.0)


def test_config_dict_round_trip_and_strict_validation() -> None:
    config = RevpConfig(range_max_m=80.0, splat_radius=2, collision="strongest")
    as_json = json.loads(json.dumps(config.to_dict()))
    assert all(isinstance(v, (int, float, str)) for v in as_json.values())
    assert RevpConfig.from_dict(as_json) == config
    with pytest.raises(ValueError, match="missing keys \\['floor'\\]"):
        RevpConfig.from_dict({k: v for k, v in as_json.items() if k != "floor"})
    with pytest.raises(ValueError, match="unknown keys \\['gain'\\]"):
        RevpConfig.from_dict({**as_json, "gain": 2.0})
    with pytest.raises(ValueError, match="splat_radius"):
        RevpConfig.from_dict({**as_json, "splat_radius": 1.5})
    for bad in (dict(floor=0.0), dict(collision="newest"), dict(power_min_db=70.0), dict(range_max_m=-1.0)):
        with pytest.raises(ValueError, match=next(iter(bad)).split("_")[0]):
            RevpConfig(**bad)


def test_benchmark_prints_its_json() -> None:
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_revp.py"
    result = subprocess.run([sys.executable, str(script), "--runs", "3", "--warmup", "0", "--points", "50"],
                            capture_output=True, text=True, timeout=120, check=True)
    report = json.loads(result.stdout)
    for case in ("revp_radius_0", "revp_radius_1", "letterbox_1920x1080"):
        assert report[case]["runs"] == 3 and report[case]["p90_ms"] >= report[case]["median_ms"] > 0

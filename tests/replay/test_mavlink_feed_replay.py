"""The MAVLink obstacle feed replayed on what perception published gives its reference messages; a
change that alters them fails until ``python tests/replay/update_refs.py --only mavlink_feed``
regenerates them (mavlink_feed_replay.py says how)."""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest
from mavlink_feed_replay import TOLERANCES, UPDATE, differences, run_feed
from process_replay import published_payloads, replay_config

from edge_runtime.interfaces.messages import decode_perception, encode_perception
from edge_runtime.mavlink.sectors import CELL_OCCUPIED, UINT16_MAX


@pytest.fixture(scope="module")
def payloads() -> list[bytes]:
    return published_payloads()


@pytest.fixture(scope="module")
def replayed(payloads: list[bytes]) -> dict:
    return run_feed(payloads)


def test_the_feed_gives_its_reference_messages(replayed: dict) -> None:
    frames = replayed["frames"]
    assert len(frames) >= 3
    for frame in frames:  # a frame is sent up to stale_ms after its capture, never later
        assert frame["fresh_unsynced"] and frame["at_limit_synced"]
        assert frame["stale_unsynced"] is None and frame["stale_synced"] is None
        distances = frame["fresh_unsynced"]["distances"]
        assert len(distances) == 72 and UINT16_MAX in distances and min(distances) < 10_000  # seen and unseen
    problems = differences(replayed)
    assert not problems, f"the obstacle feed's messages changed; if meant, run `{UPDATE}`:\n" + "\n".join(problems)


def test_one_occupied_cell_nearer_than_the_reading_fails(payloads: list[bytes], replayed: dict) -> None:
    frame = decode_perception(payloads[0])
    ahead = replayed["frames"][0]["fresh_unsynced"]["distances"][36]  # the sector just right of the bow
    assert ahead > 300
    cells = frame.grid.cells.copy()
    cells[int(2.0 / frame.grid.cell_m), cells.shape[1] // 2] = CELL_OCCUPIED  # 2 m ahead, just right of the bow
    frame.grid.cells = cells
    problems = differences(run_feed([encode_perception(frame.detections, frame.grid), *payloads[1:]]))
    assert problems and all("frames[0]" in p and ".distances[" in p for p in problems), problems
    assert any(".distances[36]: 200 != " in p for p in problems), problems


def test_one_detection_moved_nearer_than_the_grid_fails(payloads: list[bytes]) -> None:
    """In the recorded frames the grid's occupied cells are nearer than every ranged detection, so
    the references alone would not notice a change to how detections enter the sectors; this does."""
    frame = decode_perception(payloads[1])
    ranged = next(i for i, d in enumerate(frame.detections.detections) if d.position_body_m is not None)
    frame.detections.detections[ranged] = replace(frame.detections.detections[ranged], position_body_m=(1.5, 0.1))
    problems = differences(run_feed([payloads[0], encode_perception(frame.detections, frame.grid), *payloads[2:]]))
    assert any("frames[1].fresh_unsynced.distances[40]: 150 != " in p for p in problems), problems  # 3.8 deg right


def test_fields_moved_beyond_a_tolerance_fail(replayed: dict) -> None:
    within = copy.deepcopy(replayed)
    message = within["frames"][1]["fresh_synced"]
    message["increment_f"] += TOLERANCES["increment_f"] / 2
    message["angle_offset"] -= TOLERANCES["angle_offset"] / 2
    assert differences(within) == []
    for field, moved in (("increment_f", message["increment_f"] + 1e-5), ("min_distance", 99),
                         ("time_usec", message["time_usec"] + 1), ("increment", 2)):
        changed = copy.deepcopy(replayed)
        changed["frames"][1]["fresh_synced"][field] = moved
        assert [p for p in differences(changed) if f"frames[1].fresh_synced.{field}:" in p], field
    sent_stale = copy.deepcopy(replayed)
    sent_stale["frames"][2]["stale_unsynced"] = sent_stale["frames"][2]["at_limit_unsynced"]
    assert [p for p in differences(sent_stale) if "frames[2].stale_unsynced" in p]


def test_a_changed_layout_or_staleness_limit_fails(payloads: list[bytes]) -> None:
    config = replay_config()
    halved = replace(config, mavlink=replace(config.mavlink, sectors=36))
    problems = differences(run_feed(payloads, halved))
    assert any(".increment_f:" in p for p in problems) and any(".angle_offset:" in p for p in problems)
    assert any(".distances[" in p for p in problems)
    stricter = replace(config, mavlink=replace(config.mavlink, stale_ms=config.mavlink.stale_ms / 2))
    assert any(p.startswith("feed.clocks_ms.") for p in differences(run_feed(payloads, stricter)))


def test_the_replayed_inputs_are_what_perception_published(payloads: list[bytes]) -> None:
    frames = [decode_perception(payload) for payload in payloads]
    assert [f.grid.stamp for f in frames] == [f.detections.stamp for f in frames]
    assert all(np.isin(f.grid.cells, (0, 1, 2)).all() and (f.grid.cells == CELL_OCCUPIED).any() for f in frames)

"""The zenoh publisher replayed on what perception published gives its reference messages; a change
that alters them fails until ``python tests/replay/update_refs.py --only publisher`` regenerates them
(publisher_replay.py says how)."""

from __future__ import annotations

import copy
from dataclasses import replace

import pytest
import publisher_replay
from process_replay import published_payloads
from publisher_replay import POSE, TOLERANCES, UPDATE, differences, run_publisher

from edge_runtime.interfaces.messages import MessageError, decode_perception, encode_perception, split_perception
from edge_runtime.outputs.publisher import perception_messages


@pytest.fixture(scope="module")
def payloads() -> list[bytes]:
    return published_payloads()


@pytest.fixture(scope="module")
def replayed(payloads: list[bytes]) -> list[dict]:
    return run_publisher(payloads)


def test_the_publisher_gives_its_reference_messages(payloads: list[bytes], replayed: list[dict]) -> None:
    assert len(replayed) >= 3
    for payload, frame in zip(payloads, replayed):
        ring = decode_perception(payload)
        placed = frame["pose_at_limit"]["detections"]
        assert placed["vessel_pose"] == POSE and frame["no_pose"]["detections"]["vessel_pose"] is None
        assert frame["pose_stale"]["detections"]["vessel_pose"] is None  # one ms past the limit: left out
        ranged = [d for d in placed["detections"] if d["position_body_m"] is not None]
        assert ranged and all(d["lat"] is not None and d["lon"] is not None for d in ranged)
        unplaced = ("no_pose", "pose_stale")
        assert all(d["lat"] is None for case in unplaced for d in frame[case]["detections"]["detections"])
        assert frame["no_pose"]["drivable_grid"]["counts"] == ring.grid.counts()  # the grid goes out as it came
    problems = differences(replayed)
    assert not problems, f"the publisher's messages changed; if meant, run `{UPDATE}`:\n" + "\n".join(problems)


def test_a_moved_detection_is_reported_by_field(payloads: list[bytes]) -> None:
    frame = decode_perception(payloads[1])
    first = frame.detections.detections[0]
    x, y = first.position_body_m
    frame.detections.detections[0] = replace(first, position_body_m=(x + 1.0, y))
    problems = differences(run_publisher([payloads[0], encode_perception(frame.detections, frame.grid), *payloads[2:]]))
    moved = "publisher.frames[1].{case}.detections.detections[0].{field}"
    for case in ("no_pose", "pose_at_limit", "pose_stale"):
        assert any(p.startswith(moved.format(case=case, field="position_body_m[0]:")) for p in problems), problems
    assert any(p.startswith(moved.format(case="pose_at_limit", field="lat:")) for p in problems), problems
    assert not [p for p in problems if ".lat:" in p and "pose_at_limit" not in p]  # no pose: nothing placed
    assert all("frames[1]" in p for p in problems), problems


def test_one_changed_grid_cell_is_reported_by_its_hash_and_counts(payloads: list[bytes]) -> None:
    frame = decode_perception(payloads[2])
    cells = frame.grid.cells.copy()
    cells[0, 0] = (cells[0, 0] + 1) % 3
    frame.grid.cells = cells
    problems = differences(run_publisher([*payloads[:2], encode_perception(frame.detections, frame.grid)]))
    assert problems and all("frames[2]" in p and ".drivable_grid." in p for p in problems), problems
    assert any(".drivable_grid.cells_sha256:" in p for p in problems) and any(".counts." in p for p in problems)


def test_lat_lon_within_their_tolerance_pass_and_beyond_fail(replayed: list[dict]) -> None:
    within = copy.deepcopy(replayed)
    detection = within[0]["pose_at_limit"]["detections"]["detections"][0]
    detection["lat"] += TOLERANCES["lat"] / 2
    detection["lon"] -= TOLERANCES["lon"] / 2
    assert differences(within) == []
    beyond = copy.deepcopy(replayed)
    beyond[0]["pose_at_limit"]["detections"]["detections"][0]["lon"] += 1e-7  # about a centimetre east
    assert [p for p in differences(beyond) if "frames[0].pose_at_limit.detections.detections[0].lon:" in p]
    stamped = copy.deepcopy(replayed)
    stamped[0]["no_pose"]["drivable_grid"]["stamp"]["wall_ns"] += 1  # a stamp is the capture's, never ignored
    assert [p for p in differences(stamped) if "frames[0].no_pose.drivable_grid.stamp.wall_ns:" in p]


def test_another_pose_fails(payloads: list[bytes], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(publisher_replay, "POSE", {**POSE, "heading_deg": POSE["heading_deg"] + 90})
    problems = differences(run_publisher(payloads))
    assert any(p.startswith("publisher.pose:") for p in problems)
    assert any(".pose_at_limit.detections.vessel_pose.heading_deg:" in p for p in problems)
    assert any(".pose_at_limit.detections.detections[0].lat:" in p for p in problems)
    assert not [p for p in problems if ".no_pose." in p or ".pose_stale." in p]


def test_a_broken_record_publishes_nothing_and_the_grid_goes_out_unchanged(payloads: list[bytes]) -> None:
    with pytest.raises(MessageError, match="perception record: truncated"):
        perception_messages(payloads[0][:-1], None, 0)
    detections, messages = perception_messages(payloads[0], None, 0)
    assert sorted(messages) == ["detections", "drivable_grid"] and detections.seq == 0
    assert messages["drivable_grid"] == split_perception(payloads[0])[1]  # byte for byte, as the ring holds it

"""Perception replayed on recorded inputs gives its reference outputs; a change that alters them fails
until ``python tests/replay/update_refs.py`` regenerates them (process_replay.py says how)."""

from __future__ import annotations

import copy
from dataclasses import replace

import pytest
from process_replay import INPUTS, TOLERANCES, UPDATE, differences, load_inputs, replay_config, run_perception

from edge_runtime.interfaces.messages import DetectionsMsg, GridMsg


@pytest.fixture(scope="module")
def replayed() -> list[tuple[DetectionsMsg, GridMsg]]:
    return run_perception(load_inputs())


def test_the_recorded_inputs_stay_small() -> None:
    assert INPUTS.stat().st_size < 2_000_000
    inputs = load_inputs()
    assert len(inputs.camera) == len(inputs.radar) >= 3 and all(inputs.radar)


def test_perception_gives_its_reference_outputs(replayed: list[tuple[DetectionsMsg, GridMsg]]) -> None:
    assert sum(len(message.detections) for message, _ in replayed) > 0  # a replay that sees nothing proves little
    problems = differences(replayed)
    assert not problems, f"perception's outputs changed; if that is meant, run `{UPDATE}`:\n" + "\n".join(problems)


def test_outputs_moved_beyond_a_tolerance_fail(replayed: list[tuple[DetectionsMsg, GridMsg]]) -> None:
    index, (message, grid) = next((i, out) for i, out in enumerate(replayed) if out[0].detections)
    first = message.detections[0]
    within = copy.deepcopy(replayed)
    within[index][0].detections[0] = replace(first, score=first.score + TOLERANCES["score"] / 2,
                                             box_xyxy=tuple(v + 0.5 for v in first.box_xyxy))
    within[index][0].latency_ms["inference"] = 1e6  # an ignored field
    assert differences(within) == []
    moved = copy.deepcopy(replayed)
    moved[index][0].detections[0] = replace(first, box_xyxy=(first.box_xyxy[0] + 3, *first.box_xyxy[1:]))
    assert [p for p in differences(moved) if "box_xyxy[0]" in p]
    classified = copy.deepcopy(replayed)
    classified[index][0].detections[0] = replace(first, class_name="pier")
    assert [p for p in differences(classified) if "class_name" in p and "'pier'" in p]
    painted = copy.deepcopy(replayed)
    painted[index][1].cells[:20] = 0
    assert [p for p in differences(painted) if "grid cells differ" in p]


def test_a_changed_setting_changes_the_outputs_and_fails() -> None:
    strict = replay_config()
    strict = replace(strict, perception=replace(strict.perception, conf_threshold=0.9))
    problems = differences(run_perception(load_inputs(), strict))
    assert any("detections" in p for p in problems)

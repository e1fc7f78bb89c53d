"""Process replay for the zenoh publisher's per-frame output: the ``detections`` and
``drivable_grid`` messages it puts for each perception record.

Inputs: the perception ring records of the perception replay's reference outputs
(``process_replay.published_payloads``) and one fixed vessel pose record (``POSE``, as the MAVLink
bridge writes it to the ``vessel`` stream). The publisher's logic runs alone on them, with no
zenoh session and no socket: ``publisher.perception_messages`` at fixed clocks on our monotonic
clock, taken from each record's capture time: with no pose, with the pose exactly
``POSE_MAX_AGE_S`` old (still placed) and 1 ms older (left out). Each message is decoded with its
topic's decoder from the topic table. References
(``tests/data/replay/publisher/refs.json``): per frame and case, every field of the decoded
``DetectionsMsg`` but the ignored ones, and the ``GridMsg``'s header fields, cell counts and the
SHA-256 of its cells. Ignored: ``latency_ms`` (wall-clock time of each perception stage; the
replayed records carry it empty). Stamps are the recorded capture times, not a clock read now, so
they must be equal; so must everything else but ``lat`` / ``lon`` (``TOLERANCES``, float
trigonometry). Regenerate on purpose: ``python tests/replay/update_refs.py --only publisher``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path

from process_replay import compare

from edge_runtime.interfaces.messages import GridMsg, decode_perception
from edge_runtime.interfaces.pose import POSE_MAX_AGE_S, PoseRecord
from edge_runtime.outputs.publisher import perception_messages
from edge_runtime.topics import TOPIC_BY_SUFFIX

REFS = Path(__file__).resolve().parents[1] / "data" / "replay" / "publisher" / "refs.json"
UPDATE = "python tests/replay/update_refs.py --only publisher"
IGNORED = ("latency_ms",)  # wall-clock time of each perception stage: differs on every run
TOLERANCES = {"lat": 1e-9, "lon": 1e-9}  # degrees (about 0.1 mm): another libm's sin and cos
POSE = dict(lat_deg=59.9075, lon_deg=10.7255, alt_m=1.5, heading_deg=32.0, roll_deg=1.5, pitch_deg=-0.5,
            ground_speed_mps=2.4, autopilot_system=1)  # a harbour, heading north-east


def cases(capture_ns: int) -> dict[str, tuple[PoseRecord | None, int]]:
    """The pose and our clock the record is published with: the pose arrived at the capture."""
    pose = PoseRecord(mono_ns=capture_ns, **POSE)
    at_limit = capture_ns + round(POSE_MAX_AGE_S * 1e9)
    return {"no_pose": (None, capture_ns), "pose_at_limit": (pose, at_limit),
            "pose_stale": (pose, at_limit + 1_000_000)}


def grid_reference(grid: GridMsg) -> dict:
    """The grid as stored: its header, its cell counts and a hash of its cells."""
    header = {key: value for key, value in asdict(grid).items() if key != "cells"}
    return {**header, "counts": grid.counts(), "cells_sha256": hashlib.sha256(grid.cells.tobytes()).hexdigest()}


def run_publisher(payloads: list[bytes]) -> list[dict]:
    """The publisher's per-frame logic alone on perception records: per frame and case, the decoded
    messages it would put on zenoh."""
    frames = []
    for payload in payloads:
        capture_ns = decode_perception(payload).detections.stamp.mono_ns
        frame = {}
        for name, (pose, now_ns) in cases(capture_ns).items():
            _, messages = perception_messages(payload, pose, now_ns)
            detections = TOPIC_BY_SUFFIX["detections"].decode(messages["detections"])
            grid = TOPIC_BY_SUFFIX["drivable_grid"].decode(messages["drivable_grid"])
            frame[name] = {"detections": {k: v for k, v in asdict(detections).items() if k not in IGNORED},
                           "drivable_grid": grid_reference(grid)}
        frames.append(frame)
    return json.loads(json.dumps(frames))  # tuples as lists, as stored


def save_refs(frames: list[dict]) -> None:
    """One line per frame and case, so a diff of the file shows which message changed."""
    REFS.parent.mkdir(parents=True, exist_ok=True)
    lines = ["  {" + ",\n   ".join(f"{json.dumps(name)}: {json.dumps(case)}" for name, case in frame.items()) + "}"
             for frame in frames]
    REFS.write_text(f'{{"ignored": {json.dumps(list(IGNORED))}, "tolerances": {json.dumps(TOLERANCES)},\n'
                    f' "pose": {json.dumps(POSE)},\n "frames": [\n' + ",\n".join(lines) + "\n ]}\n")


def differences(frames: list[dict]) -> list[str]:
    """Every way the published messages differ from the references beyond the tolerances, one line each."""
    expected = json.loads(REFS.read_text())
    problems = [] if expected["pose"] == POSE else [f"publisher.pose: {POSE} != reference {expected['pose']}"]
    return problems + compare("publisher.frames", frames, expected["frames"], TOLERANCES)

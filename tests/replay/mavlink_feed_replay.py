"""Process replay for the MAVLink bridge's obstacle feed, the output the autopilot acts on.

Inputs: the perception ring records of the perception replay's reference outputs (exactly what
perception published for each recorded frame, ``process_replay.published_payloads``). The feed's
logic runs alone on them, with no link and no socket: each record decoded as the feed decodes it,
its sectors (``feed.frame_reading``) and the OBSTACLE_DISTANCE it would send
(``feed.obstacle_distance``) at fixed clocks taken from the record's capture time: at the capture,
at ``stale_ms`` after it (still sent) and 1 ms later (never sent), each once before TIMESYNC
answered and once with an autopilot clock ``AUTOPILOT_OFFSET_NS`` ahead of ours. References
(``tests/data/replay/mavlink_feed/refs.json``): per frame and clock, every field of the message
(``null`` for none). Distances, the whole-degree increment, min/max distance, sensor, frame and
``time_usec`` (the capture stamp of the record, not a wall clock read now) must be equal;
``increment_f`` and ``angle_offset`` may move by ``TOLERANCES``. Nothing is ignored.
Regenerate on purpose: ``python tests/replay/update_refs.py --only mavlink_feed``.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from process_replay import compare, replay_config

from edge_runtime.config import RuntimeConfig
from edge_runtime.interfaces.messages import decode_perception
from edge_runtime.mavlink.bridge import settings_from_config
from edge_runtime.mavlink.feed import capture_ns, frame_reading, obstacle_distance
from edge_runtime.mavlink.sectors import SectorMapper
from edge_runtime.mavlink.timesync import TimeSync

REFS = Path(__file__).resolve().parents[1] / "data" / "replay" / "mavlink_feed" / "refs.json"
UPDATE = "python tests/replay/update_refs.py --only mavlink_feed"
TOLERANCES = {"increment_f": 1e-6, "angle_offset": 1e-6}  # degrees; float arithmetic, sent as float32
AUTOPILOT_OFFSET_NS = 123_456_789_000  # the synced clocks' autopilot time minus ours


def clocks_ms(stale_ms: float) -> dict[str, float]:
    """The ages of the frame, from its capture, at which the feed is asked what it would send."""
    return {"fresh": 0.0, "at_limit": stale_ms, "stale": stale_ms + 1.0}


def synced(now_ns: int) -> TimeSync:
    """A TIMESYNC that got one answer with no delay from an autopilot ``AUTOPILOT_OFFSET_NS`` ahead."""
    timesync = TimeSync()
    timesync.answer(now_ns + AUTOPILOT_OFFSET_NS, timesync.request(now_ns), now_ns)
    return timesync


def run_feed(payloads: list[bytes], config: RuntimeConfig | None = None) -> dict:
    """The feed's logic alone on perception records: per frame and clock, the OBSTACLE_DISTANCE sent."""
    settings = settings_from_config(config or replay_config())
    mapper = SectorMapper(settings.layout)
    clocks = clocks_ms(settings.stale_ms)
    frames = []
    for payload in payloads:
        frame = decode_perception(payload)
        reading = frame_reading(mapper, frame)
        capture = capture_ns(frame)
        sent = {}
        for name, age_ms in clocks.items():
            now_ns = capture + round(age_ms * 1e6)
            for sync_name, timesync in (("unsynced", TimeSync()), ("synced", synced(now_ns))):
                message = obstacle_distance(frame, reading, now_ns, settings.stale_ms, timesync)
                sent[f"{name}_{sync_name}"] = None if message is None else asdict(message)
        frames.append(sent)
    return {"clocks_ms": clocks, "frames": frames}


def save_refs(outputs: dict) -> None:
    REFS.parent.mkdir(parents=True, exist_ok=True)
    """One line per frame and clock, so a diff of the file shows which message changed."""
    frames = ["  {" + ",\n   ".join(f"{json.dumps(clock)}: {json.dumps(message)}" for clock, message in frame.items())
              + "}" for frame in outputs["frames"]]
    REFS.write_text(f'{{"tolerances": {json.dumps(TOLERANCES)},\n "clocks_ms": {json.dumps(outputs["clocks_ms"])},\n'
                    f' "frames": [\n' + ",\n".join(frames) + "\n ]}\n")


def differences(outputs: dict) -> list[str]:
    """Every way the feed's messages differ from the references beyond the tolerances, one line each."""
    expected = json.loads(REFS.read_text())
    got = json.loads(json.dumps(outputs))  # as stored
    return compare("feed", got, {key: expected[key] for key in ("clocks_ms", "frames")}, TOLERANCES)

"""Regenerate the process replay references, on purpose, after a change that is meant to alter a
replayed process's outputs: ``python tests/replay/update_refs.py`` (then look at the diff of the
refs.json files). It replays perception on its recorded inputs, then the MAVLink obstacle feed and
the zenoh publisher on perception's new references (their inputs); ``--only mavlink_feed`` or
``--only publisher`` redoes that one's alone, after a change to the sector logic or the send rules,
or to what the publisher puts on zenoh, that leaves perception as it is.

``--record`` first records new inputs: it runs the real sensors process of the embedded default
(the sim world) under the supervisor for a few seconds and keeps, for a handful of camera frames,
the camera record and the radar records perception would read beside it, straight from the rings.
Recording is only needed when the sensor records or the sim world change.
"""

from __future__ import annotations

import argparse
import sys
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import mavlink_feed_replay
import publisher_replay
from process_replay import (INPUTS, Inputs, load_inputs, published_payloads, replay_config, run_perception, save_inputs,
                            save_refs)

from edge_runtime.model_metadata import ModelMetadata
from edge_runtime.runtime import streams
from edge_runtime.runtime.processes import PROCESSES
from edge_runtime.runtime.shm import Record, unlink_instance
from edge_runtime.runtime.supervisor import Supervisor

FRAMES = 3
FIRST_FRAME_S = 1.0  # let the radar fill its window first
EVERY_NTH = 5  # spread the frames over a fraction of a second of the scene


def stamp_of(record: Record) -> tuple[int, int, int]:
    return record.stamp.seq, record.stamp.mono_ns, record.stamp.wall_ns


def record(frames: int = FRAMES) -> Inputs:
    config = replay_config()
    radar_count = ModelMetadata.from_file(config.model_path()).radar_frames + 4
    instance = f"replay{uuid.uuid4().hex[:8]}"
    supervisor = Supervisor(config, instance, [spec for spec in PROCESSES if spec.name == "sensors"])
    inputs = Inputs([], [])
    try:
        supervisor.start()
        camera, radar = streams.attach(streams.CAMERA, instance, 30), streams.attach(streams.RADAR, instance, 30)
        time.sleep(FIRST_FRAME_S)
        last, seen = -1, 0
        deadline = time.monotonic() + 60
        while len(inputs.camera) < frames and time.monotonic() < deadline:
            record = camera.wait(last, 1.0)
            if record is None:
                continue
            last, seen = record.stamp.seq, seen + 1
            if seen % EVERY_NTH:
                continue
            inputs.camera.append((stamp_of(record), record.payload))
            inputs.radar.append([(stamp_of(r), r.payload) for r in radar.recent(radar_count)])
        if len(inputs.camera) < frames:
            raise SystemExit(f"recorded only {len(inputs.camera)} of {frames} camera frames in 60 s")
    finally:
        supervisor.stop()
        unlink_instance(instance)
    return inputs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--record", action="store_true", help="record new inputs from the sim world first")
    parser.add_argument("--only", choices=("perception", "mavlink_feed", "publisher"),
                        help="regenerate one process's references (default: perception, then the feed and the "
                             "publisher on them)")
    args = parser.parse_args()
    if args.only in (None, "perception"):
        if args.record or not INPUTS.exists():
            save_inputs(record())
            print(f"{INPUTS}: {INPUTS.stat().st_size / 1e6:.2f} MB")
        outputs = run_perception(load_inputs())
        save_refs(outputs)
        for i, (message, grid) in enumerate(outputs):
            print(f"frame {i}: {len(message.detections)} detections, degraded {message.degraded}, grid {grid.counts()}")
    if args.only in (None, "mavlink_feed"):
        sent = mavlink_feed_replay.run_feed(published_payloads())
        mavlink_feed_replay.save_refs(sent)
        for i, frame in enumerate(sent["frames"]):
            fresh = frame["fresh_unsynced"]["distances"]
            print(f"feed frame {i}: {sum(d < 65535 for d in fresh)} of {len(fresh)} sectors observed, "
                  f"sent at {[clock for clock, message in frame.items() if message]}")
    if args.only in (None, "publisher"):
        published = publisher_replay.run_publisher(published_payloads())
        publisher_replay.save_refs(published)
        for i, frame in enumerate(published):
            placed = sum(d["lat"] is not None for d in frame["pose_at_limit"]["detections"]["detections"])
            print(f"publisher frame {i}: {len(frame['no_pose']['detections']['detections'])} detections, "
                  f"{placed} placed by the pose, grid {frame['no_pose']['drivable_grid']['counts']}")


if __name__ == "__main__":
    main()

"""The replay driver plays a WaterScenes folder (written by `usv-train synth`): camera and radar at the
recorded timestamps or a given rate, looping, with corrupt files counted and skipped."""

from __future__ import annotations

import argparse
import dataclasses
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from edge_runtime.config import config_from_toml
from edge_runtime.drivers import SourceError, build_source
from edge_runtime.interfaces.records import decode_camera, decode_radar
from edge_runtime.runtime.health import read_health
from edge_runtime.runtime.processes import ProcessSpec
from edge_runtime.runtime.shm import LatestRing, ring_name
from edge_runtime.runtime.supervisor import Supervisor
from edge_runtime.synth import cli as synth_cli
from edge_runtime.waterscenes import formats

FRAMES = 4
SPACING_S = 60.0  # the synthetic dataset stamps frames a minute apart
SPEED = 600.0  # -> 0.1 s of playback between frames


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("replay") / "ws"
    parser = argparse.ArgumentParser(prog="usv-train")
    synth_cli.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["synth", "--out", str(root), "--frames", str(FRAMES), "--size", "160x90", "--seed", "5"])
    assert args.handler(args) == 0
    return root


def replay_config(root: Path, **replay: object):
    lines = "\n".join(f"{k} = {str(v).lower() if isinstance(v, bool) else v}" for k, v in replay.items())
    return config_from_toml(
        f'[camera]\ndriver = "replay"\nwidth = 160\nheight = 90\n[radar]\ndriver = "replay"\n'
        f'[camera.replay]\npath = "{root}"\n{lines}\n', "test.toml")


def play(config, count: int, timeout_s: float = 20.0) -> tuple[list, object]:
    source = build_source(config.camera)
    source.open()
    readings = []
    deadline = time.monotonic() + timeout_s
    while len(readings) < count and time.monotonic() < deadline:
        for reading in source.read(0.05):
            readings.append((reading, source.name, source.calibration))
    source.close()
    return readings, source


def test_camera_and_radar_at_recorded_timestamps_looping(dataset: Path) -> None:
    readings, source = play(replay_config(dataset, speed=SPEED, loop=True), 2 * FRAMES + 4)
    kinds = [r.kind for r, _, _ in readings]
    assert kinds[: 2 * FRAMES] == ["radar", "camera"] * FRAMES  # each frame's radar first, then its image
    camera = [(r, name, calib) for r, name, calib in readings if r.kind == "camera"]
    times = np.array([r.capture_mono_ns for r, _, _ in camera], np.float64) / 1e9
    gaps = np.diff(times[:FRAMES])
    assert np.allclose(gaps, SPACING_S / SPEED, atol=0.03), gaps
    ids = sorted(p.stem for p in (dataset / "image").iterdir())
    for (reading, name, calib), frame_id in zip(camera, ids + ids):
        assert name.endswith(frame_id)
        assert np.array_equal(reading.data, formats.read_image(dataset / "image" / f"{frame_id}.jpg"))
        assert np.allclose(calib.P, formats.read_calib(dataset / "calib" / f"{frame_id}.txt").P)
    radar = [r for r, _, _ in readings if r.kind == "radar"]
    expected = formats.read_radar_csv(dataset / "radar" / f"{ids[0]}.csv")
    assert np.array_equal(radar[0].data.data, expected.data, equal_nan=True)
    assert np.array_equal(radar[FRAMES].data.data, expected.data, equal_nan=True)  # looped back to the start
    assert source.counters["loops"] == 1 and source.counters["bad_images"] == 0


def test_fixed_rate_and_the_end_of_a_recording(dataset: Path) -> None:
    readings, source = play(replay_config(dataset, rate_hz=25, loop=False), 2 * FRAMES + 1, timeout_s=1.5)
    assert len(readings) == 2 * FRAMES  # and no more: the recording ended
    times = np.array([r.capture_mono_ns for r, _, _ in readings if r.kind == "camera"], np.float64) / 1e9
    assert np.allclose(np.diff(times), 1 / 25, atol=0.02)
    assert source.finished


def test_corrupt_jpeg_and_bad_radar_csv_are_counted_and_skipped(dataset: Path, tmp_path: Path,
                                                                caplog: pytest.LogCaptureFixture) -> None:
    broken = tmp_path / "broken"
    import shutil

    shutil.copytree(dataset, broken)
    ids = sorted(p.stem for p in (broken / "image").iterdir())
    jpeg = broken / "image" / f"{ids[1]}.jpg"
    jpeg.write_bytes(jpeg.read_bytes()[: len(jpeg.read_bytes()) // 2])
    (broken / "radar" / f"{ids[2]}.csv").write_text("timestamp,range,doppler\n1.0,abc,2\n")
    readings, source = play(replay_config(broken, rate_hz=50, loop=False), 2 * FRAMES - 2, timeout_s=5)
    frames = [(r.kind, name.split("/")[-1]) for r, name, _ in readings]
    assert frames == [("radar", ids[0]), ("camera", ids[0]), ("radar", ids[1]), ("camera", ids[2]),
                      ("radar", ids[3]), ("camera", ids[3])]
    assert source.counters["bad_images"] == 1 and source.counters["bad_radar"] == 1
    assert jpeg.name in caplog.text and f"{ids[2]}.csv" in caplog.text


def test_missing_folder_is_a_source_error(tmp_path: Path) -> None:
    source = build_source(replay_config(tmp_path / "nowhere").camera)
    with pytest.raises(SourceError, match="nowhere: no such folder"):
        source.open()


def test_replay_through_the_driver_process_into_the_rings(dataset: Path) -> None:
    """The real process: spawned, stamping, writing both rings, camera resized to the configured size."""
    config = replay_config(dataset, speed=SPEED, loop=True)
    config = dataclasses.replace(config, camera=dataclasses.replace(config.camera, width=80, height=45))
    instance = f"test_{uuid.uuid4().hex[:10]}"
    supervisor = Supervisor(config, instance, [ProcessSpec("sensors", "edge_runtime.drivers.process:main", True,
                                                           lambda c: True)])
    supervisor.start()
    try:
        camera = LatestRing.attach(ring_name(instance, "camera"), timeout_s=30)
        radar = LatestRing.attach(ring_name(instance, "radar"), timeout_s=30)
        seen: list = []
        deadline = time.monotonic() + 30
        while len(seen) < 6 and time.monotonic() < deadline:
            record = camera.wait(seen[-1].stamp.seq if seen else -1, timeout_s=0.5)
            if record is not None:
                seen.append(decode_camera(record.payload))
        assert len(seen) == 6
        assert [f.stamp.seq for f in seen] == list(range(seen[0].stamp.seq, seen[0].stamp.seq + 6))
        assert all(f.image.shape == (45, 80, 3) for f in seen)
        original = formats.read_calib(next((dataset / "calib").iterdir()))
        assert np.allclose(seen[0].calib.P[0], original.P[0] * 0.5)  # the projection scaled with the pixels
        gaps = np.diff([f.stamp.mono_ns for f in seen]) / 1e9
        # a loop also plays 0.1 s after the last frame; a late frame (a loaded machine) is stamped on arrival
        assert abs(np.median(gaps) - SPACING_S / SPEED) < 0.02 and np.all((gaps > 0.03) & (gaps < 0.3)), gaps
        newest_radar = decode_radar(radar.latest().payload)
        assert len(newest_radar.points) > 0 and newest_radar.source.startswith("replay:")
        time.sleep(0.5)  # health is published every 0.25 s
        health = read_health(instance, ["sensors"])["sensors"]
        assert health.state == "ok" and health.counters["camera_frames"] >= 6
        assert health.counters["resized_frames"] >= 6
        camera.close()
        radar.close()
    finally:
        supervisor.stop()

"""OpenCV camera source, on real video files (MJPG/avi written here) and a real HTTP stream.

Each frame of the test clips carries its index as 8 black/white blocks, so a test can tell which
frame it got after JPEG compression.
"""

from __future__ import annotations

import functools
import http.server
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_runtime.drivers.base import SourceError
from edge_runtime.drivers.camera import OpenCvCamera, classify_source

WIDTH, HEIGHT = 160, 120


def write_clip(path: Path, frames: int, fps: float) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (WIDTH, HEIGHT))
    assert writer.isOpened()
    for index in range(frames):
        image = np.full((HEIGHT, WIDTH, 3), 40, np.uint8)
        for bit in range(8):
            if (index >> bit) & 1:
                image[: HEIGHT // 2, bit * 20 : (bit + 1) * 20] = 255
        writer.write(image)
    writer.release()
    return path


def frame_index(image: np.ndarray) -> int:
    height, width = image.shape[:2]
    step = width / 8
    blocks = [image[: height // 2, int(bit * step) + 3 : int((bit + 1) * step) - 3].mean() > 128 for bit in range(8)]
    return sum(int(on) << bit for bit, on in enumerate(blocks))


def play(camera: OpenCvCamera, within_s: float, pause_s: float = 0.0) -> tuple[list, str]:
    """Read until the source raises (the file ended) or time is up."""
    readings = []
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            readings += camera.read(0.5)
        except SourceError as error:
            return readings, error.reason
        time.sleep(pause_s)
    return readings, ""


@pytest.mark.parametrize(
    ("source", "backend", "kind", "api"),
    [
        (0, "auto", "device", "v4l2"),
        ("2", "auto", "device", "v4l2"),
        ("/dev/video1", "auto", "device", "v4l2"),
        ("v4l2src ! videoconvert ! appsink drop=true", "auto", "pipeline", "gstreamer"),
        ("rtsp://cam.local:554/stream1", "auto", "stream", "ffmpeg"),
        ("https://cam.local/mjpeg", "auto", "stream", "ffmpeg"),
        ("recordings/trip.avi", "auto", "file", "any"),
        ("recordings/trip.avi", "gstreamer", "file", "gstreamer"),
    ],
)
def test_classify_source(source, backend, kind, api) -> None:
    target = classify_source(source, backend)
    assert (target.kind, target.backend) == (kind, api)


def test_classify_source_rejects_unknown_backend() -> None:
    with pytest.raises(ValueError, match="expected one of auto, v4l2, gstreamer, ffmpeg"):
        classify_source(0, "directshow")


def test_file_plays_every_frame_in_order_at_its_rate(tmp_path: Path) -> None:
    clip = write_clip(tmp_path / "clip.avi", frames=8, fps=15)
    camera = OpenCvCamera(str(clip))
    camera.open()
    started = time.monotonic()
    try:
        readings, end = play(camera, within_s=5)
    finally:
        camera.close()
    elapsed = time.monotonic() - started
    assert "ended after 8 frames" in end and str(clip) in end
    assert [frame_index(r.data) for r in readings] == list(range(8))
    assert all(r.kind == "camera" and r.data.shape == (HEIGHT, WIDTH, 3) and r.data.dtype == np.uint8 for r in readings)
    stamps = [r.capture_mono_ns for r in readings]
    assert stamps == sorted(stamps)
    assert elapsed >= 7 / 15 * 0.9  # paced at the file's 15 fps, not decoded flat out


def test_slow_reader_gets_only_the_newest_frame_and_never_one_twice(tmp_path: Path) -> None:
    clip = write_clip(tmp_path / "clip.avi", frames=30, fps=50)
    camera = OpenCvCamera(str(clip))
    camera.open()
    try:
        readings, end = play(camera, within_s=5, pause_s=0.07)
    finally:
        camera.close()
    indices = [frame_index(r.data) for r in readings]
    assert "ended" in end
    assert indices == sorted(set(indices))  # strictly increasing: never an old frame, never one twice
    assert indices[-1] == 29  # the newest frame, not a stale queue
    assert max(np.diff(indices)) >= 2
    assert camera.counters["delivered"] == len(indices)
    assert camera.counters["dropped"] == 30 - len(indices)


def test_missing_and_corrupt_files_name_the_path(tmp_path: Path) -> None:
    missing = tmp_path / "no-such-clip.avi"
    with pytest.raises(SourceError, match=f"video file {missing} does not exist"):
        OpenCvCamera(str(missing)).open()
    corrupt = tmp_path / "corrupt.avi"
    corrupt.write_bytes(b"RIFF\x00\x00garbage" * 100)
    with pytest.raises(SourceError, match=f"cannot open video file {corrupt}: not a video"):
        OpenCvCamera(str(corrupt)).open()


def test_lost_file_is_reported_then_reconnected_when_restored(tmp_path: Path) -> None:
    clip = write_clip(tmp_path / "clip.avi", frames=4, fps=50)
    aside = tmp_path / "aside.avi"
    camera = OpenCvCamera(str(clip), loop=True, stale_after_s=0.4, reconnect_initial_s=0.05, reconnect_max_s=0.1)
    camera.open()
    try:
        assert play(camera, within_s=0.3)[0]  # frames flow, and keep flowing across the loop
        assert camera.counters["loops"] >= 1
        clip.rename(aside)  # the open file plays to its end; reopening it then fails
        with pytest.raises(SourceError, match=f"video file {clip} does not exist"):
            deadline = time.monotonic() + 3
            while time.monotonic() < deadline:
                camera.read(0.1)
        assert camera.counters["reconnect_failures"] >= 1
        aside.rename(clip)
        readings = []
        deadline = time.monotonic() + 3
        while not readings and time.monotonic() < deadline:
            try:
                readings = camera.read(0.1)
            except SourceError:
                pass  # still reported lost until the grabber's next attempt succeeds
        assert readings and camera.counters["reconnects"] >= 1
    finally:
        camera.close()


@pytest.fixture
def http_server(tmp_path: Path):
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(tmp_path))
    handler.log_message = lambda *args: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server.server_address[1]
    server.shutdown()
    server.server_close()


def test_http_stream_through_ffmpeg(tmp_path: Path, http_server: int) -> None:
    write_clip(tmp_path / "live.avi", frames=10, fps=30)
    camera = OpenCvCamera(f"http://127.0.0.1:{http_server}/live.avi", stale_after_s=1.0, reconnect_initial_s=0.05)
    assert camera.target.kind == "stream"
    camera.open()
    try:
        readings, _ = play(camera, within_s=1.0)
    finally:
        camera.close()
    indices = [frame_index(r.data) for r in readings]
    assert indices and all(0 <= i < 10 for i in indices)
    assert camera.counters["frames"] >= 10  # the whole stream was grabbed, the reader took the newest


def test_unreachable_stream_is_reported_without_its_password() -> None:
    with pytest.raises(SourceError, match=r"cannot open stream rtsp://admin:\*\*\*@127\.0\.0\.1:1/live") as caught:
        OpenCvCamera("rtsp://admin:hunter2@127.0.0.1:1/live", open_timeout_s=1).open()
    assert "hunter2" not in str(caught.value)


def test_gstreamer_pipeline_without_gstreamer_says_so() -> None:
    if cv2.videoio_registry.hasBackend(cv2.CAP_GSTREAMER):
        pytest.skip("this OpenCV has GStreamer")
    with pytest.raises(SourceError, match="no GStreamer backend"):
        OpenCvCamera("videotestsrc ! videoconvert ! appsink").open()


def test_read_before_open_and_bad_settings() -> None:
    with pytest.raises(SourceError, match="not open"):
        OpenCvCamera("clip.avi").read(0.1)
    with pytest.raises(ValueError, match="width and height go together"):
        OpenCvCamera("clip.avi", width=640)


def test_camera_builds_from_its_config_section() -> None:
    from edge_runtime.config import config_from_toml

    config = config_from_toml(
        '[camera]\ndriver = "opencv"\nwidth = 1280\nheight = 720\n'
        '[camera.opencv]\nsource = "rtsp://cam.local/main"\nfps = 12.0\n[radar]\ndriver = "none"\n'
    )
    camera = OpenCvCamera.from_config(config.camera)
    assert (camera.target.kind, camera.target.backend) == ("stream", "ffmpeg")
    assert (camera.width, camera.height, camera.fps, camera.buffer_size) == (1280, 720, 12.0, 1)

"""Camera through OpenCV: a V4L2 device, a GStreamer pipeline, an RTSP/HTTP stream or a video file.

A grabber thread owns the capture and keeps only the newest frame, because network streams ignore
CAP_PROP_BUFFERSIZE and a reader that falls behind must see the present, not a queue of the past.
``read()`` hands out each frame at most once (a skipped frame is counted as dropped). When the
capture fails, the grabber reconnects by itself with exponential back-off; ``read()`` reports the
outage as ``SourceError`` once no frame has come for ``stale_after_s``, so health shows it, while
the grabber keeps trying underneath. A video file is paced at its frame rate (or ``fps``) and ends
with ``SourceError`` after its last frame unless ``loop`` is set.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal
from urllib.parse import urlsplit, urlunsplit

import cv2
import numpy as np

from edge_runtime.drivers.base import SensorReading, SourceError, count
from edge_runtime.runtime.backoff import Backoff
from edge_runtime.runtime.logs import RateLimitedLog

if TYPE_CHECKING:
    from edge_runtime.config import CameraConfig

log = logging.getLogger(__name__)
per_frame_log = RateLimitedLog(log)

BACKENDS = ("auto", "v4l2", "gstreamer", "ffmpeg")
STREAM_SCHEMES = ("rtsp", "rtsps", "rtmp", "http", "https", "udp", "tcp", "srt")
CAPTURE_APIS = {"v4l2": cv2.CAP_V4L2, "gstreamer": cv2.CAP_GSTREAMER, "ffmpeg": cv2.CAP_FFMPEG, "any": cv2.CAP_ANY}
DEFAULT_FILE_FPS = 30.0
CLOSE_WAIT_S = 3.0
TargetKind = Literal["device", "pipeline", "stream", "file"]


@dataclass(frozen=True)
class CaptureTarget:
    """What a ``source`` string names and which OpenCV backend opens it."""

    kind: TargetKind
    location: str | int
    backend: str  # a key of CAPTURE_APIS

    def describe(self) -> str:
        """For messages; a password in a stream URL is masked."""
        if self.kind == "device":
            return f"V4L2 device {self.location}"
        if self.kind == "pipeline":
            return f"GStreamer pipeline '{self.location}'"
        if self.kind == "stream":
            return f"stream {_mask_password(str(self.location))}"
        return f"video file {self.location}"


def _mask_password(url: str) -> str:
    parts = urlsplit(url)
    if parts.password is None:
        return url
    host = parts.hostname or ""
    netloc = f"{parts.username}:***@{host}" + (f":{parts.port}" if parts.port else "")
    return urlunsplit(parts._replace(netloc=netloc))


def classify_source(source: str | int, backend: str = "auto") -> CaptureTarget:
    """An int, a digit string or /dev/videoN -> V4L2; a string with '!' -> GStreamer pipeline;
    rtsp/http(s)/... URL -> FFmpeg stream; anything else -> video file. ``backend`` other than
    "auto" only changes the OpenCV backend (e.g. "gstreamer" for a file)."""
    if backend not in BACKENDS:
        raise ValueError(f"camera backend {backend!r}: expected one of {', '.join(BACKENDS)}")
    text = str(source).strip()
    kind: TargetKind
    location: str | int = text
    if isinstance(source, int) or text.isdigit():
        kind, location = "device", int(text)
    elif text.startswith("/dev/video"):
        kind = "device"
    elif "!" in text:
        kind = "pipeline"
    elif urlsplit(text).scheme.lower() in STREAM_SCHEMES:
        kind = "stream"
    else:
        kind = "file"
    default = {"device": "v4l2", "pipeline": "gstreamer", "stream": "ffmpeg", "file": "any"}[kind]
    return CaptureTarget(kind, location, default if backend == "auto" else backend)


class OpenCvCamera:
    """A camera ``Source`` (drivers/base.py). ``width``/``height`` (0 = the device's default) and ``fps``
    (0 = the device's own) are requested from a V4L2 device; other sources deliver their own size
    (the driver process resizes to the configured one and scales the calibration with it). ``fps``
    also paces a video file (0 = the file's own rate)."""

    def __init__(
        self,
        source: str | int,
        width: int = 0,
        height: int = 0,
        fps: float = 0.0,
        backend: str = "auto",
        buffer_size: int = 1,
        loop: bool = False,
        stale_after_s: float = 2.0,
        reconnect_initial_s: float = 0.25,
        reconnect_max_s: float = 8.0,
        open_timeout_s: float = 5.0,
    ) -> None:
        if (width > 0) != (height > 0):
            raise ValueError(f"camera width and height go together (both 0 = the device's default), "
                             f"got {width}x{height}")
        if stale_after_s <= 0 or reconnect_initial_s <= 0 or reconnect_max_s < reconnect_initial_s:
            raise ValueError("camera timings: stale_after_s and reconnect_initial_s must be positive and "
                             "reconnect_max_s >= reconnect_initial_s")
        self.target = classify_source(source, backend)
        self.width, self.height, self.fps = width, height, fps
        self.buffer_size = buffer_size
        self.loop = loop
        self.stale_after_s = stale_after_s
        self.reconnect_initial_s = reconnect_initial_s
        self.reconnect_max_s = reconnect_max_s
        self.open_timeout_s = open_timeout_s
        self.counters: dict[str, int] = {
            "frames": 0, "delivered": 0, "dropped": 0, "reconnects": 0, "reconnect_failures": 0, "loops": 0,
            "bad_frames": 0,
        }
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._image: np.ndarray | None = None
        self._image_mono_ns = 0
        self._seq = 0
        self._returned_seq = 0
        self._last_frame_mono = 0.0
        self._down_reason: str | None = None
        self._ended = False
        self._failed: str | None = None

    @classmethod
    def from_config(cls, camera: CameraConfig) -> OpenCvCamera:
        """The source of a ``[camera]`` section with driver = "opencv"."""
        options = camera.opencv
        return cls(options.source, width=camera.width, height=camera.height, fps=options.fps,
                   backend=options.backend, buffer_size=options.buffer_size, loop=options.loop)

    # --- the source interface ---------------------------------------------------------------

    def open(self) -> None:
        """Connect once here, so a wrong path or URL is reported at once; then start the grabber."""
        if self._thread is not None:
            self.close()
        capture = self._connect()
        self._stop = threading.Event()  # per grabber: one left blocked in a read by close() stays stopped
        with self._cond:
            self._seq = self._returned_seq = 0
            self._image, self._down_reason, self._ended, self._failed = None, None, False, None
            self._last_frame_mono = time.monotonic()
        self._thread = threading.Thread(
            target=self._grab, args=(capture, self._stop), name=f"grabber {self.target.describe()}", daemon=True
        )
        self._thread.start()

    def read(self, timeout_s: float) -> list[SensorReading]:
        """The newest frame not yet returned, waiting up to ``timeout_s``; [] if none came."""
        if self._thread is None:
            raise SourceError(f"{self.target.describe()} is not open")
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if self._seq > self._returned_seq and self._image is not None:
                    count(self.counters, "dropped", self._seq - self._returned_seq - 1)
                    count(self.counters, "delivered")
                    self._returned_seq = self._seq
                    return [SensorReading("camera", self._image_mono_ns, self._image)]
                if self._failed is not None:
                    raise SourceError(f"{self.target.describe()}: {self._failed}")
                if self._ended:
                    raise SourceError(f"{self.target.describe()} ended after {self._seq} frames "
                                      "(set loop to play it again)")
                now = time.monotonic()
                silent_s = now - self._last_frame_mono
                if silent_s > self.stale_after_s:
                    why = self._down_reason or "the capture delivers nothing"
                    raise SourceError(f"no frame from {self.target.describe()} for {silent_s:.1f} s: {why}")
                if now >= deadline:
                    return []
                self._cond.wait(min(deadline - now, self.stale_after_s - silent_s + 0.01))

    def close(self) -> None:
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        thread.join(CLOSE_WAIT_S)
        if thread.is_alive():  # blocked inside a network read; it exits when that read times out
            log.warning("%s: grabber still blocked in a read after %.0f s; left to finish on its own",
                        self.target.describe(), CLOSE_WAIT_S)

    # --- the grabber --------------------------------------------------------------------------

    def _connect(self) -> cv2.VideoCapture:
        target = self.target
        what = target.describe()
        if target.kind == "file" and not Path(str(target.location)).is_file():
            raise SourceError(f"{what} does not exist (check camera.opencv.source)")
        if target.backend == "gstreamer" and not cv2.videoio_registry.hasBackend(cv2.CAP_GSTREAMER):
            raise SourceError(f"cannot open {what}: this OpenCV build has no GStreamer backend (opencv-python "
                              "wheels have none); use a V4L2 device, an RTSP/HTTP URL or a file, or an OpenCV "
                              "built with GStreamer")
        params: list[int] = []
        if target.kind == "stream":
            timeout_ms = int(self.open_timeout_s * 1000)
            params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, timeout_ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, timeout_ms]
        try:
            capture = cv2.VideoCapture(target.location, CAPTURE_APIS[target.backend], params)
        except cv2.error as error:
            raise SourceError(f"cannot open {what}: OpenCV: {error}") from None
        if not capture.isOpened():
            capture.release()
            raise SourceError(f"cannot open {what}: {self._open_hint()}")
        if target.kind == "device":
            self._configure_device(capture)
        return capture

    def _open_hint(self) -> str:
        return {
            "device": "missing, busy or not permitted (is the user in group video?)",
            "pipeline": "the pipeline does not start (test it with gst-launch-1.0; it must end in appsink)",
            "stream": f"unreachable, wrong URL or credentials, or no answer within {self.open_timeout_s:g} s",
            "file": "not a video OpenCV can decode (corrupt file or missing codec)",
        }[self.target.kind]

    def _configure_device(self, capture: cv2.VideoCapture) -> None:
        capture.set(cv2.CAP_PROP_BUFFERSIZE, self.buffer_size)
        if self.width:
            capture.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
            capture.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        if self.fps > 0:
            capture.set(cv2.CAP_PROP_FPS, self.fps)

    def _file_period_s(self, capture: cv2.VideoCapture) -> float:
        fps = self.fps if self.fps > 0 else capture.get(cv2.CAP_PROP_FPS)
        if not 0.1 <= fps <= 1000:
            log.warning("%s reports %.3g fps; playing at %g fps", self.target.describe(), fps, DEFAULT_FILE_FPS)
            fps = DEFAULT_FILE_FPS
        return 1.0 / fps

    def _grab(self, capture: cv2.VideoCapture, stop: threading.Event) -> None:
        """The grabber thread; a bug in it becomes a ``SourceError`` on the next read, not a silent stop."""
        try:
            self._grab_loop(capture, stop)
        except Exception as error:  # noqa: BLE001 - reported to the reader, which raises it
            log.exception("%s: grabber failed", self.target.describe())
            with self._cond:
                self._failed = f"grabber failed: {error!r}"
                self._cond.notify_all()

    def _grab_loop(self, capture: cv2.VideoCapture | None, stop: threading.Event) -> None:
        """Read, pace files, publish; reconnect with back-off on failure."""
        is_file = self.target.kind == "file"
        # a camera that delivered for the longest wait is stable again: its next loss retries at once
        backoff = Backoff(self.reconnect_initial_s, self.reconnect_max_s, stable_s=self.reconnect_max_s)
        wait_s = 0.0
        replaying = False  # a planned reopen at the end of a looped file, not a failure
        delivered = 0  # frames since the capture was opened
        period = self._file_period_s(capture) if is_file and capture is not None else 0.0
        next_due = time.monotonic()
        try:
            while not stop.is_set():
                if capture is None:
                    if stop.wait(wait_s):
                        break
                    try:
                        capture = self._connect()
                    except SourceError as error:
                        count(self.counters, "reconnect_failures")
                        self._mark_down(error.reason)
                        wait_s = backoff.failed()
                        replaying = False
                        continue
                    if not replaying:
                        count(self.counters, "reconnects")
                        log.info("%s: reconnected", self.target.describe())
                    replaying, delivered = False, 0
                    period = self._file_period_s(capture) if is_file else 0.0
                    next_due = time.monotonic()
                    with self._cond:
                        self._last_frame_mono = time.monotonic()  # a fresh connection gets a full grace period
                try:
                    ok, image = capture.read()
                except cv2.error as error:
                    ok, image = False, None
                    per_frame_log.warning("%s: OpenCV read error: %s", self.target.describe(), error)
                if stop.is_set():
                    break
                if not ok or image is None:
                    capture.release()
                    capture = None
                    if is_file and not self.loop:
                        with self._cond:
                            self._ended = True
                            self._cond.notify_all()
                        return
                    if is_file and delivered:
                        count(self.counters, "loops")
                        replaying, wait_s = True, 0.0
                        continue
                    self._mark_down(f"{self.target.describe()} stopped delivering (unplugged, stream ended, "
                                    "timed out, or no decodable frame)")
                    wait_s = backoff.failed()
                    continue
                image = self._conform(image)
                if image is None:
                    continue
                if is_file:
                    delay = next_due - time.monotonic()
                    if delay > 0 and stop.wait(delay):
                        break
                    next_due = max(next_due + period, time.monotonic() - period)  # late: no burst to catch up
                self._publish(image)
                backoff.succeeded()
                delivered += 1
        finally:
            if capture is not None:
                capture.release()

    def _mark_down(self, reason: str) -> None:
        with self._cond:
            first = self._down_reason is None
            self._down_reason = reason
        if first:
            log.warning("%s; reconnecting with back-off", reason)

    def _conform(self, image: np.ndarray) -> np.ndarray | None:
        """H x W x 3 uint8 BGR, or None (counted) for a frame that is not an image."""
        if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3, 4)):
            count(self.counters, "bad_frames")
            per_frame_log.warning("%s: skipped a frame of shape %s, dtype %s", self.target.describe(), image.shape,
                                  image.dtype)
            return None
        if image.ndim == 2 or image.shape[2] == 1:
            return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        if image.shape[2] == 4:
            return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
        return image

    def _publish(self, image: np.ndarray) -> None:
        now_ns = time.monotonic_ns()
        with self._cond:
            self._image, self._image_mono_ns = image, now_ns
            self._seq += 1
            self._last_frame_mono = now_ns / 1e9
            self._down_reason = None
            count(self.counters, "frames")
            self._cond.notify_all()

"""The ``mcap`` driver: a usv-edge recording played back, camera and radar together, so a voyage
runs again through the pipeline (a new model, new thresholds) and can be compared.

Camera frames come from ``/camera/image`` (JPEG, decoded to BGR), radar frames from
``/radar/points`` (every column, lossless), the calibration from ``/usv/camera_calib``; a file or
a folder of files (``[camera.mcap] path``) is read in order, one message ahead. Timing: the
recorded capture times scaled by ``speed``, or ``rate_hz`` camera frames a second (each radar
frame then plays just before the camera frame that follows it). A JPEG that does not decode is
counted (``bad_images``) and skipped; a file cut short by a kill plays up to its last whole
chunk (``truncated_files``). At the end ``finished`` is set, or it starts again with ``loop``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from edge_runtime.config import CameraConfig
from edge_runtime.drivers.base import SensorReading, SourceError, wait_until_due
from edge_runtime.recording.reader import RecordedMessage, Recording, RecordingError, radar_points
from edge_runtime.waterscenes.schema import Calibration

CAMERA_TOPIC, RADAR_TOPIC, CALIB_TOPIC = "/camera/image", "/radar/points", "/usv/camera_calib"

log = logging.getLogger(__name__)


class McapSource:
    """``Source`` (drivers/base.py) over a recording."""

    def __init__(self, section: CameraConfig) -> None:
        self.options = section.mcap
        self.path = Path(self.options.path)
        self.counters: dict[str, int] = {"bad_images": 0, "bad_radar": 0, "loops": 0, "truncated_files": 0}
        self.calibration: Calibration | None = None
        self.finished = False
        self.name = self.path.name
        self._recording: Recording | None = None
        self._messages: Iterator[RecordedMessage] | None = None
        self._pending: RecordedMessage | None = None

    @classmethod
    def from_config(cls, camera: CameraConfig) -> "McapSource":
        """The source of a ``[camera]`` section with driver = "mcap" (it delivers the radar too)."""
        return cls(camera)

    def open(self) -> None:
        try:
            self._recording = Recording.at(self.path)
        except RecordingError as error:
            raise SourceError(str(error)) from None
        self._restart()

    def _restart(self) -> None:
        self._messages = self._recording.messages({CAMERA_TOPIC, RADAR_TOPIC, CALIB_TOPIC})
        self._pending = None
        self._first_ns: int | None = None
        self._start_ns = time.monotonic_ns()
        self._camera_count = 0
        self.finished = False

    def _next(self) -> RecordedMessage | None:
        """The next camera or radar message (calibrations are taken on the way)."""
        while True:
            try:
                message = next(self._messages)
            except StopIteration:
                self.counters["truncated_files"] = len(self._recording.truncated)
                return None
            except RecordingError as error:
                raise SourceError(str(error)) from None
            if message.topic == CALIB_TOPIC:
                value = message.decoded
                self.calibration = Calibration(np.array(value["T_camera_radar"]), np.array(value["P"]))
                continue
            return message

    def _due_ns(self, message: RecordedMessage) -> int:
        if self._first_ns is None:
            self._first_ns = message.log_time_ns
        if self.options.rate_hz > 0:  # radar plays with the camera frame after it
            return self._start_ns + int(self._camera_count / self.options.rate_hz * 1e9)
        return self._start_ns + int((message.log_time_ns - self._first_ns) / self.options.speed)

    def read(self, timeout_s: float) -> list[SensorReading]:
        if self._messages is None:
            raise RuntimeError("McapSource.read before open")  # a programming error, not a lost device
        if self._pending is None:
            self._pending = self._next()
            if self._pending is None:
                if not self.options.loop:
                    self.finished = True
                    time.sleep(timeout_s)
                    return []
                self.counters["loops"] += 1
                self._restart()
                return []
        message = self._pending
        due_ns = self._due_ns(message)
        late_ns = wait_until_due(due_ns, timeout_s)
        if late_ns is None:
            return []
        self._pending = None
        due_ns += late_ns
        if message.topic == CAMERA_TOPIC:
            self._camera_count += 1
            image = cv2.imdecode(np.frombuffer(message.decoded.data, np.uint8), cv2.IMREAD_COLOR)
            if image is None:
                self.counters["bad_images"] += 1
                log.warning("mcap: a /camera/image message at %d ns is not a JPEG; skipped", message.log_time_ns)
                return []
            self.name = f"{self.path.name}@{message.log_time_ns}"
            return [SensorReading("camera", due_ns, image)]
        try:
            points = radar_points(message.decoded)
        except (RecordingError, ValueError) as error:
            self.counters["bad_radar"] += 1
            log.warning("mcap: radar frame at %d ns skipped: %s", message.log_time_ns, error)
            return []
        return [SensorReading("radar", due_ns, points)]

    def close(self) -> None:
        self._messages = None
        self._pending = None

"""The ``replay`` driver: a WaterScenes-layout folder played back, camera and radar together.

Each frame gives one camera reading (image/<id>) and one radar reading (radar/<id>.csv), at
their recorded times: the camera at the frame's timestamp (information_list.csv, else the
newest radar time, else a timestamp-like id), the radar at its own CSV timestamps. ``speed``
scales recorded time, ``rate_hz > 0`` replaces it with a fixed frame rate, and pauses longer
than ``max_gap_s`` (recordings jump between sessions) are shortened. A frame is loaded while the
previous one waits for its due time. A corrupt image, radar CSV or calibration is counted
(``bad_images``, ``bad_radar``, ``bad_calib``), logged with the file and what is wrong, and
skipped; the rest of the frame still plays. A missing folder is a ``SourceError`` (reopened with
back-off, the driver reports it), and so is a folder that disappears while it plays or a whole pass
of the recording without one readable frame: without that the driver would spin through unreadable
frames as fast as it can. An exhausted recording without ``loop`` sets ``finished``.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge_runtime.config import CameraConfig
from edge_runtime.drivers.base import SensorReading, SourceError, wait_until_due
from edge_runtime.runtime.logs import RateLimitedLog
from edge_runtime.waterscenes import formats
from edge_runtime.waterscenes.formats import FormatError
from edge_runtime.waterscenes.reader import WaterScenes
from edge_runtime.waterscenes.schema import Calibration, RadarPoints

UNTIMED_STEP_S = 0.1  # a frame with no recorded time (or the first again, looping) plays this long after the last

log = logging.getLogger(__name__)
per_frame_log = RateLimitedLog(log)


@dataclass
class _Event:
    due_s: float  # playback seconds since the start
    kind: str
    data: np.ndarray | RadarPoints
    frame_id: str
    calib: Calibration | None = None


def _as_float(text: str) -> float | None:
    try:
        return float(text)
    except (TypeError, ValueError):
        return None


class ReplaySource:
    """``Source`` (drivers/base.py) over a WaterScenes folder."""

    def __init__(self, section: CameraConfig) -> None:
        self.options = section.replay
        self.root = Path(self.options.path)
        self.counters: dict[str, int] = {"bad_images": 0, "bad_radar": 0, "bad_calib": 0, "loops": 0,
                                         "untimed_frames": 0}
        self.calibration: Calibration | None = None
        self.finished = False
        self.name = self.root.name
        self._dataset: WaterScenes | None = None
        self._times: dict[str, float] = {}
        self._ids: list[str] = []
        self._queue: deque[_Event] = deque()

    @classmethod
    def from_config(cls, camera: CameraConfig) -> "ReplaySource":
        """The source of a ``[camera]`` section with driver = "replay" (it delivers the radar too)."""
        return cls(camera)

    def open(self) -> None:
        try:
            self._dataset = WaterScenes(self.root)
        except FileNotFoundError as error:
            raise SourceError(str(error)) from None
        self._ids = self._dataset.ids()
        if not self._ids:
            raise SourceError(f"{self.root}: image/ holds no frames to replay")
        info_path = self.root / "information_list.csv"
        info = formats.read_information_list(info_path, problems=[]) if info_path.is_file() else {}
        # pandas may have written frame 00001 as 1
        by_number = {str(int(k)) if k.isdigit() else k: row for k, row in info.items()}
        self._times = {}
        for frame_id in self._ids:
            row = by_number.get(str(int(frame_id)) if frame_id.isdigit() else frame_id, {})
            recorded = _as_float(row.get("timestamp", ""))
            if recorded is not None:
                self._times[frame_id] = recorded
        self._index = 0
        self._last_recorded: float | None = None
        self._last_due: float | None = None
        self._queue.clear()
        self.finished = False
        self._start_ns = time.monotonic_ns()

    def _load_frame(self, frame_id: str) -> list[_Event]:
        """The frame's camera and radar events (what of them is readable), due times assigned."""
        files = self._dataset.files(frame_id)
        image = radar = calib = None
        try:
            image = formats.read_image(files.image)
        except FormatError as error:
            self._bad("bad_images", error)
        if files.radar is not None:
            try:
                radar = formats.read_radar_csv(files.radar)
            except FormatError as error:
                self._bad("bad_radar", error)
        if files.calib is not None:
            try:
                calib = formats.read_calib(files.calib)
            except FormatError as error:
                self._bad("bad_calib", error)
        radar_time = None
        if radar is not None:
            finite = radar["timestamp"][np.isfinite(radar["timestamp"])]
            radar_time = float(np.median(finite)) if len(finite) else None
        camera_time = self._times.get(frame_id, radar_time)
        if camera_time is None and "." in frame_id:
            camera_time = _as_float(frame_id)
        camera_due = self._due(camera_time)
        events = []
        if radar is not None:
            offset = 0.0
            if self.options.rate_hz == 0 and radar_time is not None and camera_time is not None:
                gap = self.options.max_gap_s
                offset = float(np.clip((radar_time - camera_time) / self.options.speed, -gap, gap))
            events.append(_Event(camera_due + offset, "radar", radar, frame_id))
        if image is not None:
            events.append(_Event(camera_due, "camera", image, frame_id, calib))
        return sorted(events, key=lambda e: (e.due_s, e.kind != "radar"))  # radar first: it pairs with the image

    def _due(self, recorded: float | None) -> float:
        """Playback time of the next frame: 0 for the first, then one (scaled, capped) step later."""
        if recorded is None:
            self.counters["untimed_frames"] += 1
        if self.options.rate_hz > 0:
            step = 1.0 / self.options.rate_hz
        elif recorded is None or self._last_recorded is None:  # untimed, or the first frame after a loop
            step = UNTIMED_STEP_S
        else:
            step = float(np.clip((recorded - self._last_recorded) / self.options.speed, 0.0, self.options.max_gap_s))
        if recorded is not None:
            self._last_recorded = recorded
        self._last_due = 0.0 if self._last_due is None else self._last_due + step
        return self._last_due

    def _bad(self, counter: str, error: FormatError) -> None:
        self.counters[counter] += 1
        per_frame_log.warning("replay: skipped %s", error, key=counter)  # each kind of bad file its own window

    def _refill(self) -> bool:
        """Queue the next frame's events; False at the end of a recording that does not loop.
        Raises ``SourceError`` when the folder is gone or a whole pass found nothing readable."""
        empty = 0  # frames in a row that gave no event
        while not self._queue:
            if empty >= len(self._ids):
                if not self.root.is_dir():
                    raise SourceError(f"{self.root}: the folder disappeared while it played")
                raise SourceError(f"{self.root}: none of its {len(self._ids)} frames is readable")
            if self._index == len(self._ids):
                if not self.options.loop:
                    self.finished = True
                    return False
                self._index = 0
                self._last_recorded = None  # the first frame again: one step after the last
                self.counters["loops"] += 1
            frame_id = self._ids[self._index]
            self._index += 1
            self._queue.extend(self._load_frame(frame_id))
            empty = 0 if self._queue else empty + 1
        return True

    def read(self, timeout_s: float) -> list[SensorReading]:
        if self._dataset is None:
            raise RuntimeError("ReplaySource.read before open")  # a programming error, not a lost device
        if not self._refill():
            time.sleep(timeout_s)
            return []
        event = self._queue[0]
        due_ns = self._start_ns + int(event.due_s * 1e9)
        late_ns = wait_until_due(due_ns, timeout_s)
        if late_ns is None:
            return []
        due_ns += late_ns  # late (a slow disk): stamped when it really became available
        self._queue.popleft()
        if event.kind == "camera":
            self.calibration = event.calib
        self.name = f"{self.root.name}/{event.frame_id}"
        return [SensorReading(event.kind, due_ns, event.data)]

    def close(self) -> None:
        self._dataset = None
        self._queue.clear()

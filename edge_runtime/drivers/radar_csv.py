"""WaterScenes radar CSV replay: a folder of ``radar/<id>.csv`` played at the recorded timestamps.

Frames go out in frame-id order (numeric ids and Unix-timestamp ids alike), each when its recorded
time comes round again on the monotonic clock, scaled by ``speed``. A pause longer than
``max_gap_s`` (the gap between two recorded sequences) or a time that runs backwards is played as
``fallback_period_s`` and counted, so a replay never stalls for hours. Files are parsed by the
dataset's own ``read_radar_csv``: a bad file is counted and skipped, a bad row is counted and the
rest of its frame kept. The end of the recording is a ``SourceError`` unless ``loop`` is set.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from edge_runtime.drivers.base import SensorReading, SourceError, count
from edge_runtime.waterscenes.formats import FormatError, read_radar_csv
from edge_runtime.waterscenes.reader import frame_sort_key, list_folder
from edge_runtime.waterscenes.schema import RadarPoints

if TYPE_CHECKING:
    from edge_runtime.config import RadarConfig

log = logging.getLogger(__name__)


class RadarCsvReplay:
    """A radar ``Source`` (drivers/base.py). ``path`` is a WaterScenes root (its ``radar/`` is used) or the
    folder of CSVs itself."""

    def __init__(
        self,
        path: str | Path,
        speed: float = 1.0,
        loop: bool = True,
        max_gap_s: float = 1.0,
        fallback_period_s: float = 0.1,
    ) -> None:
        if speed <= 0 or max_gap_s <= 0 or fallback_period_s <= 0:
            raise ValueError("radar replay: speed, max_gap_s and fallback_period_s must be positive")
        self.path = Path(path)
        self.speed = speed
        self.loop = loop
        self.max_gap_s = max_gap_s
        self.fallback_period_s = fallback_period_s
        self.counters: dict[str, int] = {
            "frames": 0, "bad_files": 0, "bad_rows": 0, "time_jumps": 0, "untimed_frames": 0, "loops": 0,
        }
        self._files: list[Path] = []
        self._index = 0
        self._pending: RadarPoints | None = None  # the next frame, due at _due_ns
        self._due_ns = 0  # monotonic time the pending frame goes out
        self._last_time: float | None = None
        self._good_this_pass = 0

    @classmethod
    def from_config(cls, radar: RadarConfig) -> RadarCsvReplay:
        """The source of a ``[radar]`` section with driver = "radar_csv"."""
        options = radar.radar_csv
        return cls(options.path, speed=options.speed, loop=options.loop, max_gap_s=options.max_gap_s)

    @property
    def folder(self) -> Path:
        return self.path / "radar" if (self.path / "radar").is_dir() else self.path

    def open(self) -> None:
        folder = self.folder
        if not folder.is_dir():
            raise SourceError(f"radar replay folder {self.path} does not exist (check radar.radar_csv.path)")
        files = list_folder(folder, (".csv",))
        if not files:
            raise SourceError(f"radar replay: no radar CSVs in {folder} (expected radar/<id>.csv files)")
        self._files = [files[frame_id] for frame_id in sorted(files, key=frame_sort_key)]
        self._index = 0
        self._pending = None
        self._last_time = None
        self._good_this_pass = 0
        self._due_ns = time.monotonic_ns()

    def read(self, timeout_s: float) -> list[SensorReading]:
        """The frames whose time has come, waiting up to ``timeout_s`` for the next one."""
        if not self._files:
            raise SourceError(f"radar replay of {self.path} is not open")
        deadline_ns = time.monotonic_ns() + int(timeout_s * 1e9)
        readings: list[SensorReading] = []
        while True:
            if self._pending is None:
                try:
                    self._pending = self._next_frame()
                except SourceError:
                    if readings:
                        return readings  # the end is reported on the next read
                    raise
            wait_ns = self._due_ns - time.monotonic_ns()
            if wait_ns > 0:
                if readings:
                    return readings
                if self._due_ns > deadline_ns:
                    time.sleep(max(0, deadline_ns - time.monotonic_ns()) / 1e9)
                    return readings
                time.sleep(wait_ns / 1e9)
            readings.append(SensorReading("radar", self._due_ns, self._pending))
            count(self.counters, "frames")
            self._pending = None

    def close(self) -> None:
        self._files = []
        self._pending = None

    def _next_frame(self) -> RadarPoints:
        """Read files until a good one; schedule it after the previous frame."""
        while True:
            if self._index >= len(self._files):
                self._end_of_pass()
            path = self._files[self._index]
            self._index += 1
            problems: list[FormatError] = []
            try:
                points = read_radar_csv(path, problems=problems)
            except FormatError as error:
                count(self.counters, "bad_files")
                log.warning("radar replay: skipped %s", error)
                continue
            if problems:
                count(self.counters, "bad_rows", len(problems))
                log.warning("radar replay: %d bad rows skipped in %s (first: %s)", len(problems), path,
                            problems[0].detail)
            self._good_this_pass += 1
            self._schedule(self._recorded_time(points), path)
            return points

    def _end_of_pass(self) -> None:
        if self._good_this_pass == 0:
            raise SourceError(f"radar replay: none of the {len(self._files)} CSVs in {self.folder} is readable "
                              "(see the warnings above)")
        if not self.loop:
            raise SourceError(f"radar replay of {self.folder} finished after {len(self._files)} files "
                              "(set radar.radar_csv.loop to play it again)")
        count(self.counters, "loops")  # going back to the first time stamp plays as a time jump
        self._index = 0
        self._good_this_pass = 0

    def _recorded_time(self, points: RadarPoints) -> float:
        stamps = points["timestamp"]
        finite = stamps[np.isfinite(stamps)]
        return float(np.median(finite)) if len(finite) else float("nan")

    def _schedule(self, recorded: float, path: Path) -> None:
        """Due time of this frame: the recorded gap after the previous one, scaled by ``speed``."""
        previous = self._last_time
        if np.isfinite(recorded):
            self._last_time = recorded
        if previous is None and np.isfinite(recorded):
            return  # the first frame goes out at once
        if not np.isfinite(recorded):
            count(self.counters, "untimed_frames")
            gap_s = self.fallback_period_s
        else:
            gap_s = recorded - previous
            if not 0 <= gap_s <= self.max_gap_s:
                count(self.counters, "time_jumps")
                log.info("radar replay: %s is %.3f s after the previous frame; played %.3f s after it",
                         path.name, gap_s, self.fallback_period_s)
                gap_s = self.fallback_period_s
        # a reader far behind resumes near the present instead of bursting through the backlog
        earliest = time.monotonic_ns() - int(self.max_gap_s * 1e9)
        self._due_ns = max(self._due_ns + int(gap_s / self.speed * 1e9), earliest)

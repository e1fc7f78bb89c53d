"""Pair each camera frame with the radar frames of its window, and accumulate them into one cloud.

A camera frame captured at t takes the newest ``count`` radar frames captured in
``[t - window_s, t]`` (the model's ``radar_frames``; ``[perception] radar_window_s``): never a
frame from after the image, so the pairing is causal and matches the training data (each image
with the radar frames before it). No frame in the window means the radar is lost: the caller runs
camera-only on an empty REVP map and says so.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

from edge_runtime.preprocess.revp import accumulate
from edge_runtime.waterscenes.schema import RadarPoints


class _Stamp(Protocol):
    seq: int
    mono_ns: int


class StampedRadar(Protocol):
    """What sync needs of a radar frame (interfaces.records.RadarFrame is one)."""

    stamp: _Stamp
    points: RadarPoints


@dataclass(frozen=True)
class RadarWindow:
    """The radar frames paired with one camera frame, accumulated."""

    seqs: list[int]  # oldest first; empty when the radar is lost
    points: RadarPoints  # every return of the window, with an ``age_s`` column
    newest_age_s: float | None  # camera capture minus the newest radar capture; None when lost

    @property
    def lost(self) -> bool:
        return not self.seqs


def select_window(camera_mono_ns: int, frames: Sequence[StampedRadar], count: int,
                  window_s: float) -> list[StampedRadar]:
    """The newest ``count`` frames captured in ``[camera - window_s, camera]``, oldest first.
    ``frames`` may come in any order (a ring's recent records, a replay)."""
    if count < 1:
        raise ValueError(f"radar frame count must be >= 1, got {count}")
    if not window_s > 0:
        raise ValueError(f"radar window must be a positive number of seconds, got {window_s!r}")
    earliest = camera_mono_ns - int(window_s * 1e9)
    eligible = sorted((f for f in frames if earliest <= f.stamp.mono_ns <= camera_mono_ns),
                      key=lambda f: (f.stamp.mono_ns, f.stamp.seq))
    return eligible[-count:]


def radar_window(camera_mono_ns: int, frames: Sequence[StampedRadar], count: int, window_s: float) -> RadarWindow:
    """Select and accumulate. Every point is stamped with its frame's capture time (monotonic
    seconds), so ``age_s`` is measured on one clock whatever the driver wrote into ``timestamp``
    (replayed files carry the recording's times)."""
    chosen = select_window(camera_mono_ns, frames, count, window_s)
    if not chosen:
        return RadarWindow([], accumulate([]), None)
    restamped = []
    for frame in chosen:
        data = frame.points.data.copy()
        data[:, frame.points.columns.index("timestamp")] = frame.stamp.mono_ns / 1e9
        restamped.append(RadarPoints(data, frame.points.columns))
    newest_age = (camera_mono_ns - chosen[-1].stamp.mono_ns) / 1e9
    return RadarWindow([f.stamp.seq for f in chosen], accumulate(restamped), newest_age)

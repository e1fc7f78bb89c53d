"""What every sensor source shares: the reading it returns, the error it raises, and the conversion
of radar returns into WaterScenes columns.

A source (``Source`` below) is opened, read and closed by the generic driver process
(drivers/process.py). It raises
``SourceError`` only when the device or stream is lost (the process reopens it with back-off); a bad
packet or frame is counted in ``source.counters`` and skipped, because one corrupt datagram must
never take the radar down.
"""

from __future__ import annotations

import time
from typing import Any, Literal, NamedTuple, Protocol

import numpy as np

from edge_runtime.waterscenes.schema import RadarPoints, radar_spherical

SensorKind = Literal["camera", "radar"]


class SourceError(RuntimeError):
    """The device or stream is gone (unplugged, not found, silent too long); ``reason`` says which."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class SensorReading(NamedTuple):
    """One camera image (H x W x 3 uint8 BGR) or one radar frame, with its capture time.

    ``capture_mono_ns`` is ``time.monotonic_ns()`` at capture where the source knows it, else None
    (the driver process stamps it on arrival).
    """

    kind: SensorKind
    capture_mono_ns: int | None
    data: np.ndarray | RadarPoints


class Source(Protocol):
    counters: dict[str, int]

    @classmethod
    def from_config(cls, section: Any) -> "Source": ...  # its [camera] or [radar] section

    def open(self) -> None: ...

    def read(self, timeout_s: float) -> list[SensorReading]: ...

    def close(self) -> None: ...


def count(counters: dict[str, int], name: str, amount: int = 1) -> None:
    counters[name] = counters.get(name, 0) + amount


class SilenceWatch:
    """Turns "no valid frame for too long" into a ``SourceError``: a radar that stops talking is
    lost, not an empty sea."""

    def __init__(self, what: str, after_s: float) -> None:
        if after_s <= 0:
            raise ValueError(f"silence timeout must be positive, got {after_s}")
        self.what = what
        self.after_s = after_s
        self.last_mono_ns = time.monotonic_ns()

    def heard(self) -> None:
        self.last_mono_ns = time.monotonic_ns()

    def check(self) -> None:
        silent_s = (time.monotonic_ns() - self.last_mono_ns) / 1e9
        if silent_s > self.after_s:
            raise SourceError(f"no valid frame from {self.what} for {silent_s:.1f} s (limit {self.after_s:g} s)")


def wait_until_due(due_ns: int, timeout_s: float) -> int | None:
    """Pace a recorded or simulated event to the monotonic clock: sleep until ``due_ns`` when it falls
    within this read's ``timeout_s``, then return how late the event is (0 when on time, else the
    nanoseconds it is overdue, for the source to re-stamp or re-anchor); None, after sleeping the
    whole timeout, when it is not due yet. One read never blocks longer than its timeout."""
    now_ns = time.monotonic_ns()
    if due_ns > now_ns + timeout_s * 1e9:
        time.sleep(timeout_s)
        return None
    if due_ns > now_ns:
        time.sleep((due_ns - now_ns) / 1e9)
        return 0
    return now_ns - due_ns


def radar_points_from_xyz(
    xyz: np.ndarray,
    doppler: np.ndarray,
    power: np.ndarray,
    timestamp: float,
) -> RadarPoints:
    """Points given in the WaterScenes radar frame (X right, Y down, Z forward, metres) -> all columns.

    Range, azimuth and elevation from ``radar_spherical``, as the synthetic radar and the dataset
    have them. A live radar has no image projection, object labels or ego-motion compensation: u, v,
    comp_height, comp_velocity are NaN, label and instance -1.
    """
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    n = len(xyz)
    distance, azimuth, elevation = radar_spherical(xyz)
    return RadarPoints.from_columns(
        timestamp=np.full(n, timestamp, np.float64),
        range=distance,
        doppler=np.asarray(doppler, np.float64).reshape(n),
        azimuth=azimuth,
        elevation=elevation,
        power=np.asarray(power, np.float64).reshape(n),
        x=xyz[:, 0],
        y=xyz[:, 1],
        z=xyz[:, 2],
        label=np.full(n, -1.0),
        instance=np.full(n, -1.0),
    )

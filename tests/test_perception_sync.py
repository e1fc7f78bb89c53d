"""Camera-radar pairing: the newest radar frames of the window, never one from after the image,
accumulated on one clock; an empty window is "radar lost"."""

from __future__ import annotations

import numpy as np
import pytest

from edge_runtime.interfaces.records import RadarFrame
from edge_runtime.perception.sync import radar_window, select_window
from edge_runtime.runtime.stamps import Stamp
from edge_runtime.waterscenes.schema import RadarPoints

MS = 1_000_000


def _frame(seq: int, mono_ms: int, points: int = 3, recorded_time: float = 0.0) -> RadarFrame:
    cloud = RadarPoints.from_columns(timestamp=np.full(points, recorded_time), range=np.full(points, 10.0 + seq),
                                     x=np.zeros(points), y=np.zeros(points), z=np.full(points, 10.0 + seq))
    return RadarFrame(Stamp(seq, mono_ms * MS, 0), cloud, "test")


FRAMES = [_frame(s, 1000 + 66 * s) for s in range(8)]  # 15 Hz: 1000, 1066, ..., 1462 ms


def test_newest_frames_before_the_image_in_any_order() -> None:
    camera = 1300 * MS  # between frame 4 (1264) and frame 5 (1330)
    chosen = select_window(camera, FRAMES[::-1], count=3, window_s=0.5)
    assert [f.stamp.seq for f in chosen] == [2, 3, 4]  # oldest first, none after the image
    assert [f.stamp.seq for f in select_window(camera, FRAMES, 1, 0.5)] == [4]


def test_the_window_bounds_how_old_a_frame_may_be() -> None:
    camera = 1300 * MS
    assert [f.stamp.seq for f in select_window(camera, FRAMES, count=5, window_s=0.15)] == [3, 4]
    assert select_window(5000 * MS, FRAMES, count=3, window_s=0.2) == []


def test_accumulated_window_stamps_points_with_capture_times() -> None:
    # replayed files carry recorded times that may even run backwards (a loop): ignored
    frames = [_frame(0, 1000, 2, recorded_time=99.0), _frame(1, 1066, 4, recorded_time=5.0)]
    window = radar_window(1100 * MS, frames, count=3, window_s=0.5)
    assert window.seqs == [0, 1] and not window.lost
    assert len(window.points) == 6
    np.testing.assert_allclose(np.sort(window.points["age_s"]), [0, 0, 0, 0, 0.066, 0.066], atol=1e-9)
    assert window.newest_age_s == pytest.approx(0.034)


def test_no_frame_in_the_window_is_radar_lost() -> None:
    window = radar_window(9000 * MS, FRAMES, count=3, window_s=0.2)
    assert window.lost and window.seqs == [] and len(window.points) == 0 and window.newest_age_s is None


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="count"):
        select_window(0, FRAMES, 0, 0.2)
    with pytest.raises(ValueError, match="positive number of seconds"):
        select_window(0, FRAMES, 1, 0.0)

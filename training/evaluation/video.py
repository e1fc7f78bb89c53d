"""An mp4 of overlay frames for `usv-train predict --video`; a no-op when no path is given, so the
caller writes every frame the same way either way."""

from __future__ import annotations

from pathlib import Path
from types import TracebackType

import cv2
import numpy as np


class VideoSink:
    """Context manager: ``write`` BGR frames of one size; the file is finalised on exit."""

    def __init__(self, path: Path | None, fps: float) -> None:
        if path is not None and not fps > 0:
            raise ValueError(f"--fps {fps}: the frame rate must be > 0")
        self.path = path
        self.fps = fps
        self._writer: cv2.VideoWriter | None = None
        self._size: tuple[int, int] | None = None

    def __enter__(self) -> "VideoSink":
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, traceback: TracebackType | None
    ) -> None:
        if self._writer is not None:
            self._writer.release()

    def write(self, frame_bgr: np.ndarray) -> None:
        if self.path is None:
            return
        size = (int(frame_bgr.shape[1]), int(frame_bgr.shape[0]))
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, size)
            if not self._writer.isOpened():
                raise OSError(f"{self.path}: OpenCV cannot open an mp4 writer here (is the folder writable?)")
            self._size = size
        if size != self._size:
            raise ValueError(f"{self.path}: frame of {size[0]}x{size[1]} in a video of {self._size[0]}x{self._size[1]}")
        self._writer.write(np.ascontiguousarray(frame_bgr))

"""Letterboxing: fit an image into the model's input size without distortion, and carry the exact
transform so boxes, masks and radar points land on the same pixels as the image.

Pixel convention (used everywhere in edge_runtime): coordinates are continuous and pixel ``i``
covers ``[i, i + 1)``, so its centre is ``i + 0.5``. A box ``x1, y1, x2, y2`` is the outer edges
of what it covers (a box over pixels 10..19 is ``10, ..., 20``). A point at ``u`` falls in pixel
``floor(u)``. This is the convention of ``cv2.resize`` (half-pixel centres), so a coordinate maps
by a plain multiply-and-add with no half-pixel terms:

    u_dst = u_src * scale_x + pad_x        u_src = (u_dst - pad_x) / scale_x

``scale`` is the uniform factor ``min(dst_w / src_w, dst_h / src_h)``; the image is resized to
``resized_size`` (rounded to whole pixels) and placed at ``(pad_x, pad_y)``. The per-axis factors
``resized / src`` differ from ``scale`` only by that rounding; they are what the mapping uses, so
points follow exactly where ``cv2.resize`` put the image's pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from edge_runtime.waterscenes.schema import SEMANTIC_IGNORE

_DICT_KEYS = ("src_width", "src_height", "dst_width", "dst_height", "scale", "pad_x", "pad_y")


def _check_size(name: str, size: tuple[int, int]) -> tuple[int, int]:
    """Sizes are (width, height) of positive ints; anything else is a caller bug worth naming."""
    if len(size) != 2 or not all(isinstance(s, (int, np.integer)) and s > 0 for s in size):
        raise ValueError(f"{name} must be (width, height) with positive integers, got {size!r}")
    return int(size[0]), int(size[1])


def _resized_length(length: int, scale: float, limit: int) -> int:
    # round half up (not banker's rounding), never 0, never past the destination
    return min(limit, max(1, math.floor(length * scale + 0.5)))


def _coords(array: np.ndarray, width: int, name: str) -> np.ndarray:
    coords = np.asarray(array, np.float64)
    if coords.ndim == 1 and coords.size == width:
        coords = coords.reshape(1, width)
    if coords.ndim != 2 or coords.shape[1] != width:
        raise ValueError(f"{name} must have shape (N, {width}), got {np.shape(array)}")
    return coords


@dataclass(frozen=True)
class LetterboxTransform:
    """Where the source image went inside the destination canvas; see the module docstring."""

    src_size: tuple[int, int]
    dst_size: tuple[int, int]
    scale: float
    pad_x: int
    pad_y: int

    def __post_init__(self) -> None:
        # frozen: normalise lists or numpy ints from callers into plain int tuples
        object.__setattr__(self, "src_size", _check_size("src_size", self.src_size))
        object.__setattr__(self, "dst_size", _check_size("dst_size", self.dst_size))
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"scale must be a positive finite number, got {self.scale!r}")
        (rw, rh), (dw, dh) = self.resized_size, self.dst_size
        if not (0 <= self.pad_x <= dw - rw and 0 <= self.pad_y <= dh - rh):
            raise ValueError(
                f"padding ({self.pad_x}, {self.pad_y}) puts the {rw}x{rh} resized image outside the "
                f"{dw}x{dh} canvas; build the transform with letterbox_transform()"
            )

    @property
    def resized_size(self) -> tuple[int, int]:
        """(width, height) of the image content inside the canvas."""
        (sw, sh), (dw, dh) = self.src_size, self.dst_size
        return _resized_length(sw, self.scale, dw), _resized_length(sh, self.scale, dh)

    @property
    def scale_xy(self) -> tuple[float, float]:
        """The exact per-axis factors that coordinates map with (``scale`` up to rounding)."""
        (rw, rh), (sw, sh) = self.resized_size, self.src_size
        return rw / sw, rh / sh

    def _check_shape(self, array: np.ndarray, what: str) -> None:
        sw, sh = self.src_size
        if array.ndim not in (2, 3) or array.shape[:2] != (sh, sw):
            raise ValueError(
                f"{what} has shape {array.shape}, but this transform was built for a {sw}x{sh} "
                f"(width x height) source: expected ({sh}, {sw}) or ({sh}, {sw}, C)"
            )

    def _canvas(self, content: np.ndarray, pad_value: float) -> np.ndarray:
        dw, dh = self.dst_size
        rw, rh = self.resized_size
        fill = np.asarray(pad_value).astype(content.dtype)
        if not np.array_equal(fill, pad_value, equal_nan=True):
            raise ValueError(f"pad_value {pad_value!r} does not fit dtype {content.dtype}; pass one that does")
        canvas = np.full((dh, dw) + content.shape[2:], fill, content.dtype)
        canvas[self.pad_y : self.pad_y + rh, self.pad_x : self.pad_x + rw] = content
        return canvas

    def image(self, img: np.ndarray, pad_value: float = 114) -> np.ndarray:
        """Resize (area averaging when shrinking, bilinear when enlarging) and pad."""
        self._check_shape(img, "image")
        interpolation = cv2.INTER_AREA if self.scale < 1 else cv2.INTER_LINEAR
        resized = cv2.resize(img, self.resized_size, interpolation=interpolation)
        return self._canvas(resized.reshape(resized.shape[:2] + img.shape[2:]), pad_value)

    def mask(self, mask: np.ndarray, pad_value: int = SEMANTIC_IGNORE) -> np.ndarray:
        """Nearest neighbour: each destination pixel takes the source pixel under its centre.

        Done with numpy indexing rather than cv2 so it follows the module's convention exactly,
        for any dtype (bool, uint8, int64 instance ids) and any channel count.
        """
        self._check_shape(mask, "mask")
        (rw, rh), (sx, sy) = self.resized_size, self.scale_xy
        cols = np.minimum(np.floor((np.arange(rw) + 0.5) / sx).astype(np.intp), self.src_size[0] - 1)
        rows = np.minimum(np.floor((np.arange(rh) + 0.5) / sy).astype(np.intp), self.src_size[1] - 1)
        return self._canvas(mask[rows[:, None], cols[None, :]], pad_value)

    def points_to(self, uv: np.ndarray) -> np.ndarray:
        """Source pixel coordinates (N, 2) to destination coordinates; NaN stays NaN."""
        sx, sy = self.scale_xy
        return _coords(uv, 2, "uv") * (sx, sy) + (self.pad_x, self.pad_y)

    def points_from(self, uv: np.ndarray) -> np.ndarray:
        """Destination pixel coordinates (N, 2) back to the source image."""
        sx, sy = self.scale_xy
        return (_coords(uv, 2, "uv") - (self.pad_x, self.pad_y)) / (sx, sy)

    def boxes_to(self, xyxy: np.ndarray) -> np.ndarray:
        """Boxes (N, 4) to the destination; not clipped (a box past the image edge stays past it)."""
        return self.points_to(_coords(xyxy, 4, "xyxy").reshape(-1, 2)).reshape(-1, 4)

    def boxes_from(self, xyxy: np.ndarray) -> np.ndarray:
        """Boxes (N, 4) from the destination back to the source image; not clipped."""
        return self.points_from(_coords(xyxy, 4, "xyxy").reshape(-1, 2)).reshape(-1, 4)

    def to_dict(self) -> dict[str, float | int]:
        """Flat and JSON-safe (floats round-trip exactly through json)."""
        return dict(zip(_DICT_KEYS, (*self.src_size, *self.dst_size, self.scale, self.pad_x, self.pad_y)))

    @classmethod
    def from_dict(cls, values: dict[str, float | int]) -> "LetterboxTransform":
        missing = [k for k in _DICT_KEYS if k not in values]
        if missing:
            raise ValueError(f"letterbox transform dict lacks {missing}; it needs all of {list(_DICT_KEYS)}")
        try:
            ints = {k: int(values[k]) for k in _DICT_KEYS if k != "scale"}
            scale = float(values["scale"])
        except (TypeError, ValueError) as exc:
            raise ValueError(f"letterbox transform dict has a non-numeric field: {exc}") from None
        return cls(
            src_size=(ints["src_width"], ints["src_height"]),
            dst_size=(ints["dst_width"], ints["dst_height"]),
            scale=scale,
            pad_x=ints["pad_x"],
            pad_y=ints["pad_y"],
        )


def letterbox_transform(src_size: tuple[int, int], dst_size: tuple[int, int]) -> LetterboxTransform:
    """The transform that fits ``src_size`` into ``dst_size`` (both (width, height)), centred.

    Padding is whole pixels so the image content starts on a pixel edge; an odd leftover pixel
    goes to the right or bottom.
    """
    sw, sh = _check_size("src_size", src_size)
    dw, dh = _check_size("dst_size", dst_size)
    scale = min(dw / sw, dh / sh)
    rw, rh = _resized_length(sw, scale, dw), _resized_length(sh, scale, dh)
    return LetterboxTransform((sw, sh), (dw, dh), scale, (dw - rw) // 2, (dh - rh) // 2)

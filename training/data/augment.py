"""Training augmentation: one geometric placement shared by image, radar map, boxes and mask, and
weather/light effects on the image alone.

Geometry. A ``Placement`` is: an optional left-right mirror of the source frame, the shared
letterbox transform onto a *content canvas* of a jittered size (scale), and a whole-pixel offset
of that canvas on the model input (translate / letterbox jitter). The resampling step is the
shared ``LetterboxTransform``: the image through ``.image()``, the mask through ``.mask()``
(nearest neighbour), boxes through ``.boxes_to()``, and the radar *points* through
``revp_map`` itself, so the sparse REVP map is rendered after the geometry instead of being
resampled (no value is smeared into an empty pixel; empty stays exactly 0). The offset is a
plain array copy, so it cannot misalign anything. Without augmentation the placement is the
plain letterbox the runtime uses, unchanged.

Photometric effects (albumentations, RGB, on the visible image content only): weather (rain,
fog, sun flare, lens droplets), light (darkness, gamma, brightness and colour), blur (box,
defocus, motion) and sensor noise. Their random state is set per item from a seed the dataset
derives from (seed, epoch, index), never from albumentations' own or any global state.
"""

from __future__ import annotations

import math
import os
import random
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from edge_runtime.preprocess.letterbox import LetterboxTransform, letterbox_transform
from edge_runtime.preprocess.projection import radar_pixels
from edge_runtime.waterscenes.schema import Calibration, RadarPoints

Rect = tuple[int, int, int, int]  # x0, y0, x1, y1: pixels x0..x1-1, y0..y1-1


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation strengths; plain data so the experiment config records it (``to_dict``).

    ``scale_range`` multiplies the letterbox fit (1 = the runtime's size); ``translate`` is the
    largest shift of the content as a fraction of the input width / height. Each ``*_p`` is the
    chance that one effect of that group is applied. Boxes narrower or lower than
    ``min_box_size`` pixels after the geometry are dropped with their classes.
    """

    flip_p: float = 0.5
    scale_range: tuple[float, float] = (0.75, 1.25)
    translate: float = 0.1
    weather_p: float = 0.3
    light_p: float = 0.3
    blur_p: float = 0.1
    noise_p: float = 0.2
    min_box_size: float = 2.0

    def __post_init__(self) -> None:
        scale = np.atleast_1d(np.asarray(self.scale_range, dtype=object)).tolist()
        numbers = [(f.name, getattr(self, f.name)) for f in fields(self) if f.name != "scale_range"]
        for name, value in numbers + [("scale_range", s) for s in scale]:
            real = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
            if not (real and math.isfinite(value)):
                raise ValueError(f"AugmentConfig.{name} must be a finite number, got {value!r}")
        object.__setattr__(self, "scale_range", tuple(float(s) for s in scale))
        for name in ("flip_p", "weather_p", "light_p", "blur_p", "noise_p"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"AugmentConfig.{name} is a probability in [0, 1], got {value!r}")
        low, high = self.scale_range if len(self.scale_range) == 2 else (math.nan, math.nan)
        if not 0.25 <= low <= high <= 4.0:
            raise ValueError(
                f"AugmentConfig.scale_range must be (low, high) with 0.25 <= low <= high <= 4, got {self.scale_range!r}"
            )
        if not 0.0 <= self.translate < 0.5:
            raise ValueError(f"AugmentConfig.translate is a fraction of the input size in [0, 0.5), got {self.translate!r}")
        if not 0.0 <= self.min_box_size < 64:
            raise ValueError(f"AugmentConfig.min_box_size must be 0..64 pixels, got {self.min_box_size!r}")

    @property
    def photometric(self) -> bool:
        return max(self.weather_p, self.light_p, self.blur_p, self.noise_p) > 0

    def to_dict(self) -> dict[str, Any]:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values["scale_range"] = list(self.scale_range)
        return values

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "AugmentConfig":
        """Strict, like ``RevpConfig.from_dict``: an unknown key is a typo, not something to ignore."""
        names = [f.name for f in fields(cls)]
        unknown = [k for k in values if k not in names]
        if unknown:
            raise ValueError(f"augment config: unknown keys {unknown}; expected some of {names}")
        return cls(**values)


@dataclass(frozen=True)
class Placement:
    """Where the source frame lands on the model input; see the module docstring."""

    mirror: bool
    content: LetterboxTransform
    offset: tuple[int, int]  # of the content canvas's top-left corner on the input canvas
    canvas_size: tuple[int, int]  # (width, height) of the model input

    def visible(self) -> Rect:
        """The input pixels that hold image content (the rest is padding)."""
        (rw, rh), (ox, oy), (w, h) = self.content.resized_size, self.offset, self.canvas_size
        x0, y0 = ox + self.content.pad_x, oy + self.content.pad_y
        return max(0, x0), max(0, y0), min(w, x0 + rw), min(h, y0 + rh)

    def place(self, array: np.ndarray, fill: float, spatial_axis: int = 0) -> np.ndarray:
        """Copy an array in content-canvas pixels onto the input canvas (``fill`` elsewhere); its
        rows are axis ``spatial_axis`` and its columns the next one."""
        (cw, ch), (ox, oy), (w, h) = self.content.dst_size, self.offset, self.canvas_size
        shape = list(array.shape)
        shape[spatial_axis : spatial_axis + 2] = [h, w]
        out = np.full(shape, fill, array.dtype)
        (dy, sy), (dx, sx) = _overlap(oy, ch, h), _overlap(ox, cw, w)
        if dy.stop > dy.start and dx.stop > dx.start:
            lead = (slice(None),) * spatial_axis
            out[lead + (dy, dx)] = array[lead + (sy, sx)]
        return out

    def boxes_to(self, xyxy: np.ndarray) -> np.ndarray:
        """Source-frame boxes (already mirrored when ``mirror``) to input pixels, not clipped."""
        ox, oy = self.offset
        return self.content.boxes_to(xyxy) + np.array([ox, oy, ox, oy], np.float64)


def _overlap(offset: int, length: int, limit: int) -> tuple[slice, slice]:
    """Destination and source slices of a run of ``length`` placed at ``offset`` in ``[0, limit)``."""
    start, stop = max(0, offset), min(limit, offset + length)
    return slice(start, max(start, stop)), slice(start - offset, max(start, stop) - offset)


def plain_placement(src_size: tuple[int, int], dst_size: tuple[int, int]) -> Placement:
    """The runtime's letterbox, as a placement (no mirror, no jitter)."""
    return Placement(False, letterbox_transform(src_size, dst_size), (0, 0), tuple(dst_size))


def random_placement(
    rng: np.random.Generator, src_size: tuple[int, int], dst_size: tuple[int, int], config: AugmentConfig
) -> Placement:
    """Mirror, scale and offset drawn from ``rng`` (always the same number of draws, in this order)."""
    mirror = bool(rng.random() < config.flip_p)
    scale = rng.uniform(*config.scale_range)
    shift_x, shift_y = rng.uniform(-config.translate, config.translate, size=2)
    fit_w, fit_h = letterbox_transform(src_size, dst_size).resized_size
    content_w, content_h = (max(1, math.floor(n * scale + 0.5)) for n in (fit_w, fit_h))
    width, height = dst_size
    # centred like letterbox_transform (floor), then shifted by whole pixels
    offset = (
        (width - content_w) // 2 + math.floor(shift_x * width + 0.5),
        (height - content_h) // 2 + math.floor(shift_y * height + 0.5),
    )
    return Placement(mirror, letterbox_transform(src_size, (content_w, content_h)), offset, tuple(dst_size))


def mirror_array(array: np.ndarray) -> np.ndarray:
    """Left-right mirror of an (H, W[, C]) image or mask: pixel column i becomes W - 1 - i."""
    return np.ascontiguousarray(array[:, ::-1])


def mirror_boxes(xyxy: np.ndarray, width: int) -> np.ndarray:
    """Box edges under the same mirror: x becomes width - x, so x1 and x2 swap roles."""
    xyxy = np.asarray(xyxy, np.float64).reshape(-1, 4)
    return np.stack([width - xyxy[:, 2], xyxy[:, 1], width - xyxy[:, 0], xyxy[:, 3]], axis=1)


def mirror_points(points: RadarPoints, calib: Calibration | None, width: int) -> RadarPoints:
    """The points with mirrored pixels in their u, v columns, for ``revp_map`` without a calib.

    Pixels come from the shared ``radar_pixels`` (CSV u, v, else P @ T). The mirror of a
    coordinate is ``width - u``, one ulp lower: pixel i covers [i, i + 1) and must land in
    column W - 1 - i as the image's does, which ``width - u`` misses at whole-number u (u = 0
    would leave the image). A return exactly on a pixel edge stays as ambiguous as that edge.
    REVP values (range, elevation, doppler, power) do not change under a left-right mirror.
    """
    uv = radar_pixels(points, calib)
    data = points.data.copy()
    data[:, points.columns.index("u")] = np.nextafter(width - uv[:, 0], -np.inf)
    data[:, points.columns.index("v")] = uv[:, 1]
    return RadarPoints(data, points.columns)


def clip_boxes(
    xyxy: np.ndarray, classes: np.ndarray, visible: Rect, min_size: float
) -> tuple[np.ndarray, np.ndarray]:
    """Boxes clipped to the visible content; those with a side below ``min_size`` (or no area at
    all when ``min_size`` is 0) are dropped together with their classes."""
    x0, y0, x1, y1 = visible
    clipped = np.asarray(xyxy, np.float64).reshape(-1, 4).copy()
    clipped[:, [0, 2]] = clipped[:, [0, 2]].clip(x0, x1)
    clipped[:, [1, 3]] = clipped[:, [1, 3]].clip(y0, y1)
    sides = np.minimum(clipped[:, 2] - clipped[:, 0], clipped[:, 3] - clipped[:, 1])
    keep = (sides >= min_size) & (sides > 0)
    return clipped[keep].astype(np.float32), np.asarray(classes, np.int64).reshape(-1)[keep]


class Photometric:
    """The image-only effects as one albumentations pipeline, reseeded for every item."""

    def __init__(self, config: AugmentConfig, input_size: tuple[int, int]) -> None:
        # albumentations asks PyPI for a newer version on import: never from a training worker
        os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")
        import albumentations as A  # 3 s to import: only when augmentation is on

        short_side = min(input_size)
        self.pipeline = A.Compose([
            A.OneOf([
                A.RandomRain(rain_type="drizzle", blur_value=3, brightness_coefficient=0.8, p=1.0),
                A.RandomRain(rain_type="heavy", blur_value=3, brightness_coefficient=0.7, p=1.0),
                A.RandomFog(fog_coef_range=(0.2, 0.6), alpha_coef=0.08, p=1.0),
                A.RandomSunFlare(flare_roi=(0.0, 0.0, 1.0, 0.5), src_radius=max(8, short_side // 4), p=1.0),
                A.Spatter(mode="rain", p=1.0),  # droplets on the lens
            ], p=config.weather_p),
            A.OneOf([
                A.RandomBrightnessContrast(brightness_limit=(-0.5, -0.15), contrast_limit=(-0.4, 0.0), p=1.0),
                A.RandomGamma(gamma_limit=(130, 250), p=1.0),  # gamma > 1 darkens: dusk and night
                A.RandomBrightnessContrast(brightness_limit=0.25, contrast_limit=0.25, p=1.0),
                A.HueSaturationValue(hue_shift_limit=10, sat_shift_limit=25, val_shift_limit=20, p=1.0),
            ], p=config.light_p),
            A.OneOf([
                A.Blur(blur_limit=(3, 5), p=1.0),
                A.Defocus(radius=(1, 3), alias_blur=(0.1, 0.3), p=1.0),
                A.MotionBlur(blur_limit=(3, 7), p=1.0),
            ], p=config.blur_p),
            A.OneOf([
                A.GaussNoise(std_range=(0.02, 0.08), p=1.0),
                A.ISONoise(color_shift=(0.01, 0.04), intensity=(0.1, 0.4), p=1.0),
            ], p=config.noise_p),
        ])

    def __call__(self, image_rgb: np.ndarray, seed: np.random.SeedSequence) -> np.ndarray:
        """(H, W, 3) uint8 RGB; the same seed gives the same output, in any process."""
        if min(image_rgb.shape[:2]) < 8:  # a sliver of content left by a large shift: nothing to weather
            return image_rgb
        py_seed = int(seed.generate_state(1, np.uint64)[0])
        self.pipeline.set_random_state(np.random.default_rng(seed), random.Random(py_seed))
        return self.pipeline(image=np.ascontiguousarray(image_rgb))["image"]

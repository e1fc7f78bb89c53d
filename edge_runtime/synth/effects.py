"""What the conditions do to the camera: palette, haze and fog (``Look``, applied while drawing),
exposure (time, lighting, weather), then lights, rain streaks, snow, droplets on the lens, glare
and sensor noise. The labels never change: a ship in fog is still a ship, and the radar still
sees it."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from edge_runtime.synth.camera import CameraRig
from edge_runtime.synth.conditions import Conditions
from edge_runtime.synth.render import Light, Rendered

BGR = tuple[float, float, float]


@dataclass(frozen=True)
class Look:
    """Colours and exposure that follow from the conditions."""

    sky_top: BGR
    sky_horizon: BGR
    sun_strength: float  # direct light on surfaces, 0..1
    ambient_object: float  # light on surfaces facing away from the sun
    ambient_land: float
    gain: float  # exposure after rendering
    contrast: float
    tint: BGR
    noise_sigma: float  # sensor noise, grey levels
    lights_on: bool
    haze: BGR = (235, 222, 205)  # what far things fade into: the horizon, or the fog
    visibility_m: float = 12000.0  # contrast falls to 5 % here (Koschmieder)
    veil: float = 0.0  # fog between the lens and even the nearest things
    sky_fog: float = 0.0  # how much of the sky the fog hides

    def transmittance(self, distance: np.ndarray | float) -> np.ndarray:
        return np.exp(-3.0 * np.asarray(distance, np.float64) / self.visibility_m) * (1.0 - self.veil)

    def hazed(self, color: np.ndarray, distance: np.ndarray | float) -> np.ndarray:
        """``color`` (..., 3) seen from ``distance`` (...) m away: aerial perspective, or fog.
        Applied where each thing is drawn, so fog costs no full-image pass."""
        keep = self.transmittance(distance)[..., None]
        return np.asarray(color, np.float64) * keep + np.asarray(self.haze, np.float64) * (1.0 - keep)


SKIES: dict[str, tuple[BGR, BGR]] = {
    "sunny": ((205, 145, 85), (235, 222, 205)),
    "overcast": ((170, 165, 160), (205, 205, 202)),
    "rainy": ((135, 132, 128), (172, 172, 170)),
    "snowy": ((190, 188, 186), (222, 222, 222)),
}
NIGHTFALL_SKY: tuple[BGR, BGR] = ((120, 70, 75), (120, 165, 245))
TIME_EXPOSURE = {"daytime": (1.0, (1.0, 1.0, 1.0), 1.5), "nightfall": (0.5, (0.85, 0.95, 1.15), 3.5),
                 "night": (0.14, (1.3, 1.0, 0.8), 6.0)}
LIGHTING_EXPOSURE = {"normal": (1.0, 1.0, 0.0), "dim": (0.6, 0.72, 2.5), "strong": (1.25, 1.3, 0.0)}


def look_for(conditions: Conditions) -> Look:
    top, horizon = NIGHTFALL_SKY if conditions.time == "nightfall" else SKIES[conditions.weather]
    sunny = conditions.weather == "sunny" and conditions.time == "daytime" and conditions.fog == 0
    sun = 0.55 if sunny else 0.2
    gain_t, tint, noise_t = TIME_EXPOSURE[conditions.time]
    gain_l, contrast, noise_l = LIGHTING_EXPOSURE[conditions.lighting]
    if conditions.weather in ("rainy", "snowy"):
        gain_t *= 0.85
    fog = conditions.fog
    haze = tuple(0.5 * c + 0.5 * 205.0 for c in horizon) if fog > 0 else horizon  # fog is a paler grey
    return Look(top, horizon, sun * (1.4 if conditions.lighting == "strong" else 1.0), 0.55 if sunny else 0.8,
                1.0 if sunny else 0.9, gain_t * gain_l, contrast, tint, noise_t + noise_l,
                conditions.time != "daytime", haze,
                visibility_m=400.0 - 360.0 * fog if fog > 0 else 12000.0, veil=0.3 * fog,
                sky_fog=min(1.0, 0.6 + fog) if fog > 0 else 0.0)


def _grade(image: np.ndarray, look: Look) -> np.ndarray:
    """Exposure, contrast and tint: one affine map per channel (saturating), out = a x + b."""
    scale = np.asarray(look.tint) * look.gain
    matrix = np.zeros((3, 4), np.float32)
    matrix[[0, 1, 2], [0, 1, 2]] = scale * look.contrast
    matrix[:, 3] = scale * 128.0 * (1.0 - look.contrast)
    return cv2.transform(image, matrix)


def _add_lights(image: np.ndarray, lights: list[Light], strength: float) -> np.ndarray:
    """Lamps add light (a core and a soft glow); they never darken what is behind them."""
    overlay = np.zeros_like(image)
    for light in lights:
        centre = (int(light.u), int(light.v))
        r = int(max(1, round(light.radius)))
        cv2.circle(overlay, centre, 2 * r, tuple(c * 0.3 * strength for c in light.color), -1, lineType=cv2.LINE_AA)
        cv2.circle(overlay, centre, r, tuple(c * strength for c in light.color), -1, lineType=cv2.LINE_AA)
    return cv2.add(image, overlay)


def _streaks(image: np.ndarray, rng: np.random.Generator, count: int, length: float, color: BGR, alpha: float,
             thickness: int, slant: float) -> np.ndarray:
    H, W = image.shape[:2]
    overlay = image.copy()
    x = rng.uniform(-0.1 * W, 1.1 * W, count)
    y = rng.uniform(0, H, count)
    ln = length * rng.uniform(0.5, 1.5, count)
    for xi, yi, li in zip(x, y, ln):
        cv2.line(overlay, (int(xi), int(yi)), (int(xi + slant * li), int(yi + li)), color, thickness, cv2.LINE_AA)
    return cv2.addWeighted(image, 1 - alpha, overlay, alpha, 0)


def _snow(image: np.ndarray, rng: np.random.Generator, count: int) -> np.ndarray:
    H, W = image.shape[:2]
    overlay = image.copy()
    scale = H / 1080.0
    for xi, yi, ri in zip(rng.uniform(0, W, count), rng.uniform(0, H, count), rng.uniform(1, 4, count) * scale):
        cv2.circle(overlay, (int(xi), int(yi)), max(1, int(ri)), (245, 245, 245), -1, cv2.LINE_AA)
    return cv2.addWeighted(image, 0.35, overlay, 0.65, 0)


def _droplets(image: np.ndarray, droplets: np.ndarray, t: float) -> None:
    """Water on the lens: each drop shows a blurred, inverted patch of the scene around it."""
    H, W = image.shape[:2]
    for x, y, r in droplets:
        radius = max(2, int(r * W))
        cx, cy = int(x * W), int((y + 0.003 * t) % 1.0 * H)
        x0, y0, x1, y1 = max(cx - radius, 0), max(cy - radius, 0), min(cx + radius, W), min(cy + radius, H)
        if x1 - x0 < 2 or y1 - y0 < 2:
            continue
        sx0, sy0 = max(cx - 2 * radius, 0), max(cy - 2 * radius, 0)
        sx1, sy1 = min(cx + 2 * radius, W), min(cy + 2 * radius, H)
        patch = cv2.resize(image[sy0:sy1, sx0:sx1], (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)[::-1, ::-1]
        k = max(3, (radius // 3) | 1)
        patch = cv2.GaussianBlur(patch, (k, k), 0)
        yy, xx = np.mgrid[y0:y1, x0:x1]
        d = np.sqrt((xx - cx) ** 2 + (yy - cy) ** 2) / radius
        alpha = (np.clip((1.0 - d) * 4.0, 0, 1) * 0.9).astype(np.float32)[..., None]
        roi = image[y0:y1, x0:x1].astype(np.float32)
        bright = patch.astype(np.float32) * 1.1 + 12
        image[y0:y1, x0:x1] = np.clip(roi + (bright - roi) * alpha, 0, 255).astype(np.uint8)


def _glare(image: np.ndarray, sun_uv: tuple[float, float], strength: float) -> np.ndarray:
    """Strong light: a broad bright bloom around the sun (or where it would be)."""
    H, W = image.shape[:2]
    s = 8
    yy, xx = np.mgrid[0:H:s, 0:W:s].astype(np.float32)
    d2 = ((xx - sun_uv[0]) ** 2 + (yy - sun_uv[1]) ** 2) / (0.35 * W) ** 2
    bloom = (np.exp(-d2) * 120 * strength).astype(np.uint8)
    bloom = cv2.resize(bloom, (W, H), interpolation=cv2.INTER_LINEAR)
    return cv2.add(image, cv2.merge([bloom, bloom, bloom]))


class NoiseTile:
    """Sensor noise: one Gaussian tile per world, cropped at a random offset each frame (fast)."""

    PAD = 32
    SIGMA = 16.0

    def __init__(self, width: int, height: int, rng: np.random.Generator) -> None:
        noise = rng.normal(128.0, self.SIGMA, size=(height + self.PAD, width + self.PAD, 3))
        self.tile = np.clip(noise, 0, 255).astype(np.uint8)

    def add(self, image: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
        H, W = image.shape[:2]
        dx, dy = rng.integers(0, self.PAD, size=2)
        crop = self.tile[dy:dy + H, dx:dx + W]
        scale = sigma / self.SIGMA
        return cv2.addWeighted(image, 1.0, crop, scale, -128.0 * scale)


def apply_conditions(rendered: Rendered, conditions: Conditions, look: Look, droplets: np.ndarray,
                     sun_uv: tuple[float, float],
                     t: float, noise: NoiseTile, rng: np.random.Generator) -> np.ndarray:
    """The camera image as the sensor delivers it under ``conditions``."""
    image = _grade(rendered.image, look)
    H = image.shape[0]
    if look.lights_on:
        image = _add_lights(image, rendered.lights, 1.0 if conditions.time == "night" else 0.7)
    if conditions.lighting == "strong" and conditions.time != "night":
        image = _glare(image, sun_uv, 1.0)
    if conditions.rain > 0:
        scale = H / 1080.0
        count = int(250 * conditions.rain * image.shape[1] / 1920 * 1.0)
        image = _streaks(image, rng, count, 45 * scale, (210, 210, 210), 0.35, max(1, int(round(scale))), 0.15)
    if conditions.snow:
        image = _snow(image, rng, int(350 * image.shape[1] / 1920))
    if len(droplets):
        _droplets(image, droplets, t)
    return noise.add(image, look.noise_sigma, rng)


def sun_pixel(sun_direction: np.ndarray, rig: CameraRig) -> tuple[float, float]:
    """Where the sun would be in the image (possibly outside it)."""
    d = rig.R_camera_level @ sun_direction
    if d[2] <= 1e-3:
        return rig.width / 2.0, -rig.height * 0.5
    f = rig.focal_px
    return rig.width / 2.0 + f * d[0] / d[2], rig.height / 2.0 + f * d[1] / d[2]

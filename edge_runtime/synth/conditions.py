"""Weather and light of a synthetic frame: which conditions exist, how they are drawn, and how they
are recorded in ``Sample.conditions`` (the keys of information_list.csv plus the camera effects).

The camera suffers from every condition; the radar only from rain (a little near-range clutter).
That asymmetry is the point: it is what makes camera-radar fusion worth training for.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from edge_runtime.waterscenes.schema import LIGHTING, TIME_OF_DAY, WATERWAY, WEATHER

# Camera effects that can be asked for by name; "clear" means none of them.
EFFECTS = ("clear", "fog", "droplets")
AXES: dict[str, tuple[str, ...]] = {
    "time": TIME_OF_DAY,
    "lighting": LIGHTING,
    "weather": WEATHER,
    "waterway": WATERWAY,
    "effect": EFFECTS,
}
ALIASES = {"rain": "rainy", "snow": "snowy", "day": "daytime", "dusk": "nightfall"}
CONDITION_NAMES: tuple[str, ...] = tuple(name for values in AXES.values() for name in values)

# The natural mix: roughly what a year of USV recordings looks like (mostly clear daytime).
NATURAL_WEIGHTS: dict[str, tuple[float, ...]] = {
    "time": (0.70, 0.15, 0.15),
    "lighting": (0.70, 0.18, 0.12),
    "weather": (0.50, 0.30, 0.13, 0.07),
    "waterway": (0.35, 0.25, 0.25, 0.15),
}
FOG_PROBABILITY = 0.12
DROPLET_PROBABILITY = 0.08
DROPLET_PROBABILITY_IN_RAIN = 0.45


@dataclass(frozen=True)
class Conditions:
    """One frame's conditions. ``fog`` and ``rain`` are levels in 0..1 (0 = none)."""

    time: str = "daytime"
    lighting: str = "normal"
    weather: str = "sunny"
    waterway: str = "river"
    fog: float = 0.0
    rain: float = 0.0
    droplets: bool = False

    @property
    def snow(self) -> bool:
        return self.weather == "snowy"

    def record(self) -> dict[str, str]:
        """The strings stored in ``Sample.conditions`` / information_list.csv."""
        return {
            "time": self.time,
            "lighting": self.lighting,
            "weather": self.weather,
            "waterway": self.waterway,
            "fog": _level(self.fog),
            "rain": _level(self.rain),
            "droplets": "1" if self.droplets else "0",
        }


def _level(value: float) -> str:
    return "0" if value <= 0 else f"{value:.2f}"


def parse_condition_names(names: Iterable[str] | None) -> dict[str, tuple[str, ...]] | None:
    """Group allowed names by axis (time, lighting, weather, waterway, effect).

    An axis that no name mentions keeps its natural mix. Raises ValueError naming the unknown
    name and listing the valid ones.
    """
    if names is None:
        return None
    chosen: dict[str, list[str]] = {}
    for raw in names:
        name = ALIASES.get(raw.strip().lower(), raw.strip().lower())
        axis = next((a for a, values in AXES.items() if name in values), None)
        if axis is None:
            raise ValueError(
                f"unknown condition {raw!r}; choose from {', '.join(CONDITION_NAMES)} "
                f"(aliases: {', '.join(f'{k}={v}' for k, v in ALIASES.items())})"
            )
        if name not in chosen.setdefault(axis, []):
            chosen[axis].append(name)
    if not chosen:
        raise ValueError(f"the list of conditions is empty; choose from {', '.join(CONDITION_NAMES)}")
    return {axis: tuple(values) for axis, values in chosen.items()}


def sample_conditions(rng: np.random.Generator, allowed: dict[str, tuple[str, ...]] | None) -> Conditions:
    """Draw one frame's conditions: uniformly among the allowed values of an axis, else the natural
    mix. The number of draws never depends on ``allowed``, so the same generator state gives the
    same levels whatever is allowed."""
    allowed = allowed or {}
    picks = {}
    for axis, weights in NATURAL_WEIGHTS.items():
        u = rng.random()
        values = allowed.get(axis)
        if values:
            picks[axis] = values[min(int(u * len(values)), len(values) - 1)]
        else:
            picks[axis] = AXES[axis][int(np.searchsorted(np.cumsum(weights), u * sum(weights), side="right"))]
    u_fog, u_drop, u_effect = rng.random(3)
    fog_level, rain_level = rng.uniform(0.35, 1.0, size=2)
    if "effect" in allowed:
        effects = allowed["effect"]
        effect = effects[min(int(u_effect * len(effects)), len(effects) - 1)]
        fog, droplets = effect == "fog", effect == "droplets"
    else:
        rainy = picks["weather"] == "rainy"
        fog = u_fog < FOG_PROBABILITY
        droplets = u_drop < (DROPLET_PROBABILITY_IN_RAIN if rainy else DROPLET_PROBABILITY)
    if picks["time"] == "night" and picks["lighting"] == "strong" and "lighting" not in allowed:
        picks["lighting"] = "normal"  # no sun at night; "strong" at night only when asked for
    return Conditions(
        time=picks["time"],
        lighting=picks["lighting"],
        weather=picks["weather"],
        waterway=picks["waterway"],
        fog=float(fog_level) if fog else 0.0,
        rain=float(rain_level) if picks["weather"] == "rainy" else 0.0,
        droplets=bool(droplets),
    )

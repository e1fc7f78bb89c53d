"""`usv-edge bench pipeline --views`: what the dashboard and the recorder cost perception.

The pipeline is measured with both off and with both on ([dashboard] on free loopback ports,
[recorder] into a temporary folder), alternating for ``rounds`` rounds in one run, so the two
see the same machine. Reported: each condition's frame rate and capture-to-zenoh p50 (the
median over its rounds), their ratios on / off, and the CPU the dashboard and recorder processes
used. The targets say the views must not slow perception: the rate on at least 95 % of off, the p50
at most 105 % (faster with the views on is noise, and says how large the noise is).
"""

from __future__ import annotations

import dataclasses
import statistics
import tempfile
from typing import Any

from edge_runtime.config import RuntimeConfig

TOLERANCE = 0.05
VIEW_PROCESSES = ("dashboard", "recorder")


def with_views(config: RuntimeConfig, on: bool, out: str) -> RuntimeConfig:
    from edge_runtime.bench.pipeline import free_port

    dashboard = dataclasses.replace(config.dashboard, enabled=on, foxglove_port=free_port(), web_port=free_port())
    recorder = dataclasses.replace(config.recorder, enabled=on, out=out, min_free_mb=0.0)
    return dataclasses.replace(config, dashboard=dashboard, recorder=recorder)


def compare_views(config: RuntimeConfig, duration_s: float, rounds: int, progress: bool,
                  model_from_option: bool) -> dict[str, Any]:
    from edge_runtime.bench.pipeline import measure

    runs: dict[str, list[dict]] = {"off": [], "on": []}
    with tempfile.TemporaryDirectory(prefix="usv-edge-bench-recording-") as out:
        for _ in range(rounds):
            for condition in ("off", "on"):
                runs[condition].append(measure(with_views(config, condition == "on", out), duration_s, progress,
                                               model_from_option))

    def median(condition: str, pick) -> float | None:
        values = [v for v in (pick(r) for r in runs[condition]) if v is not None]
        return round(statistics.median(values), 2) if values else None

    summary = {c: {"frames_per_s": median(c, lambda r: r["frames_per_s"]),
                   "latency_p50_ms": median(c, lambda r: r["latency_ms"]["p50"]),
                   "inference_p50_ms": median(c, lambda r: r["latency_ms"]["inference_p50"])} for c in runs}
    cpu = {name: median("on", lambda r, n=name: r["processes"].get(n, {}).get("cpu_percent"))
           for name in VIEW_PROCESSES}
    rate_ratio = _ratio(summary["on"]["frames_per_s"], summary["off"]["frames_per_s"])
    p50_ratio = _ratio(summary["on"]["latency_p50_ms"], summary["off"]["latency_p50_ms"])
    return {
        "benchmark": "pipeline-views",
        "duration_s_per_run": duration_s,
        "rounds": rounds,
        "off": summary["off"],
        "on": summary["on"],
        "on_over_off": {"frames_per_s": rate_ratio, "latency_p50": p50_ratio},
        "views_cpu_percent": cpu,
        "targets": {"rate_not_5pct_lower": None if rate_ratio is None else rate_ratio >= 1 - TOLERANCE,
                    "p50_not_5pct_higher": None if p50_ratio is None else p50_ratio <= 1 + TOLERANCE},
        "runs": runs,
    }


def _ratio(on: float | None, off: float | None) -> float | None:
    return None if not on or not off else round(on / off, 3)


def print_views(result: dict[str, Any]) -> None:
    for condition in ("off", "on"):
        row = result[condition]
        print(f"dashboard + recorder {condition:>3}: {row['frames_per_s']} frames/s, capture to zenoh p50 "
              f"{row['latency_p50_ms']} ms (inference p50 {row['inference_p50_ms']} ms)")
    ratio = result["on_over_off"]
    print(f"on / off: rate {ratio['frames_per_s']}, p50 {ratio['latency_p50']} (median of {result['rounds']} "
          f"round(s) of {result['duration_s_per_run']:g} s); CPU: "
          + ", ".join(f"{name} {cpu}%" for name, cpu in result["views_cpu_percent"].items()))
    print("targets: " + ", ".join(f"{k} {'PASS' if v else 'n/a' if v is None else 'FAIL'}"
                                  for k, v in result["targets"].items()))

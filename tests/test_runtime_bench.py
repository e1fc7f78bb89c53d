"""The pipeline benchmark's arithmetic: latency percentiles, missed messages, CPU budget, targets."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from edge_runtime.bench.pipeline import Arrivals, isolated, summarise
from edge_runtime.config import config_from_toml
from edge_runtime.interfaces.health import HealthRecord


def health(name: str, counters: dict, latency: dict | None = None) -> HealthRecord:
    return HealthRecord(name, "ok", counters=counters, latency_ms=latency or {})


def test_summary_against_the_targets() -> None:
    config = config_from_toml("")
    arrivals = Arrivals()
    arrivals.latency_ms = [40.0 + i % 10 for i in range(100)]  # 40..49 ms
    arrivals.perceived_ms = [arrivals.latency_ms[i] - (2.0 + i % 2) for i in range(100)]  # 2-3 ms before arrival
    arrivals.inference_ms = [25.0] * 100
    arrivals.other_stages_ms = [4.0 + 2.0 * (i % 2) for i in range(100)]  # each message's own: 5 ms mean
    arrivals.seqs = [s for s in range(103) if s not in (10, 50, 51)]  # three messages never arrived
    stages = {"preprocess": {"p50": 9.0}, "inference": {"p50": 25.0}, "grid": {"p50": 9.0}, "total": {"p50": 44.0}}
    start = {"perception": health("perception", {"skipped_camera": 5}), "publisher": health("publisher", {})}
    end = {"perception": health("perception", {"skipped_camera": 12}, stages),
           "publisher": health("publisher", {"dropped_perception": 1})}
    cpu = {"sensors": 90.0, "perception": 80.0, "publisher": 4.0, "mavlink": 1.0}
    rss0 = {"sensors": 100.0, "perception": 300.0, "publisher": 100.0, "mavlink": 50.0}
    rss1 = {**rss0, "perception": 310.0}
    metadata = SimpleNamespace(model_name="m", model_version="v", precision="fp32", input_size=(320, 320))
    result = summarise(config, metadata, arrivals, 10.0, cpu, rss0, rss1, start, end, {"sensors": 1})
    assert result["frames_per_s"] == 10.0
    assert result["latency_ms"]["p50"] == pytest.approx(44.5) and result["latency_ms"]["p99"] == pytest.approx(49.0)
    assert result["latency_ms"]["perceived_to_arrival_p50"] == pytest.approx(2.5)
    assert result["latency_ms"]["capture_to_perceived_p50"] == pytest.approx(42.0)
    assert result["latency_ms"]["inference_p50"] == 25.0
    assert result["latency_ms"]["inference_p99"] == 25.0
    assert result["latency_ms"]["outside_inference_p99"] == pytest.approx(49.0 - 25.0)
    assert result["drops"] == {"camera_frames_perception_skipped": 7, "perception_frames_publisher_missed": 1,
                               "detections_messages_missed": 3}
    # publisher + bridge measured, perception's non-inference stages 5 ms x 10 frames/s = 5 % (the
    # messages' own stage times, not the health window's 18 ms), the sim left out
    assert result["cpu_percent"]["outside_inference_estimate"] == pytest.approx(4.0 + 1.0 + 5.0)
    assert result["cpu_percent"]["sensor_stand_ins"] == {"sensors": 90.0}
    assert result["rss_growth_percent"] == pytest.approx(100 * 10 / 550, abs=0.01)
    assert result["targets"] == {"p50_within_inference_plus_30ms": True, "p99_within_2x_p50": True,
                                 "outside_inference_within_20pct_core": True, "rss_growth_within_5pct": True}
    assert result["processes"]["sensors"]["restarts"] == 1
    arrivals.inference_ms = [10.0] * 100  # the messages' own inference times count, not the health window's 25
    slow = summarise(config, metadata, arrivals, 10.0, {**cpu, "publisher": 30.0}, rss0,
                     {**rss0, "perception": 400.0}, start, end, {})
    assert slow["targets"] == {"p50_within_inference_plus_30ms": False, "p99_within_2x_p50": True,
                               "outside_inference_within_20pct_core": False, "rss_growth_within_5pct": False}


def test_bench_runs_on_its_own_loopback_port() -> None:
    config = isolated(config_from_toml('[zenoh]\nlisten = ["tcp/0.0.0.0:7447"]\nconnect = ["tcp/10.0.0.1:7447"]\n'))
    (endpoint,) = config.zenoh.listen
    assert endpoint.startswith("tcp/127.0.0.1:") and endpoint != "tcp/127.0.0.1:7447"
    assert config.zenoh.connect == () and config.zenoh.multicast_scouting is False

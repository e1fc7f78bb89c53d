"""`usv-edge watch`: the real command against a real publisher on loopback zenoh, and its view of
damaged payloads; with nobody to talk to it says so and exits 1."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

from helpers import RunningPublisher, free_port, running_publisher, wait_until

from edge_runtime.interfaces.messages import DetectionsMsg, StatusMsg, TimeStamp, encode_detections, encode_status
from edge_runtime.runtime.health import read_health

from edge_runtime.watch import Watch, key_expression


def _watch(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "edge_runtime.cli", "watch", *args], capture_output=True, text=True,
                          timeout=timeout)


def serving(pub: RunningPublisher) -> None:
    """Wait for the publisher's session: its health turns ok once zenoh is open."""
    wait_until(lambda: (record := read_health(pub.instance, ["publisher"])["publisher"]) is not None
               and record.state == "ok", 60, "the publisher to serve")


def test_watch_shows_rates_detections_grid_health_and_info(model_path: Path) -> None:
    with running_publisher(model_path) as (pub, _):
        stop = threading.Event()

        def perceive() -> None:
            while not stop.is_set():
                pub.write(degraded=["radar_lost"])
                time.sleep(0.1)

        writer = threading.Thread(target=perceive)
        writer.start()
        try:
            serving(pub)
            result = _watch("--connect", f"tcp/127.0.0.1:{pub.port}", "--duration", "4", "--interval", "1")
        finally:
            stop.set()
            writer.join()
    out = result.stdout
    assert result.returncode == 0, result.stderr
    assert "runtime: usv-edge 0.1.0 on vessel test-vessel, model asy-vrnet-nano untrained-seed0" in out
    assert f"alive: {pub.prefix}/alive present" in out
    assert f"{pub.prefix}/detections" in out and f"{pub.prefix}/status" in out
    assert "DEGRADED: radar_lost" in out
    assert "boat    0.90   31.5 m   -6.0 deg radar (7 returns) -1.0 m/s" in out
    assert "grid seq" in out and "occupied 200" in out
    assert "status of test-vessel: DEGRADED: radar_lost" in out
    rate_lines = [line for line in out.splitlines() if line.startswith(f"{pub.prefix}/detections")]
    assert rate_lines and float(rate_lines[-1].split()[1]) > 2.0  # about 10 Hz written


def test_the_documented_dashboard_reads_the_stream(model_path: Path) -> None:
    doc = (Path(__file__).resolve().parents[1] / "docs" / "interfaces.md").read_text()
    code = doc.split("## A ten-line dashboard", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    assert len(code.strip().splitlines()) <= 12
    with running_publisher(model_path) as (pub, _):
        serving(pub)
        code = code.replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{pub.port}")
        dashboard = subprocess.Popen([sys.executable, "-u", "-c", code], stdout=subprocess.PIPE, text=True)
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(dashboard.stdout), daemon=True)
        reader.start()
        try:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and dashboard.poll() is None:
                pub.write()
                time.sleep(0.1)
                if sum(line.rstrip().endswith("boat 0.90 31.5 -6.0 radar") for line in lines) >= 3:
                    break
        finally:
            dashboard.kill()
            dashboard.wait(10)
    shown = [line for line in lines if line.rstrip().endswith("boat 0.90 31.5 -6.0 radar")]
    assert len(shown) >= 3, lines
    assert int(shown[-1].split()[0]) < pub.seq  # the seq of a message we wrote


def test_watch_with_no_runtime_exits_1_and_says_why() -> None:
    result = _watch("--connect", f"tcp/127.0.0.1:{free_port()}", "--duration", "1")
    assert result.returncode == 1
    assert "cannot reach" in result.stderr or "nothing arrived" in result.stderr


def test_view_reports_damaged_payloads_and_resolves_keys() -> None:
    view = Watch()
    view.receive("usv/v/perception/drivable_grid", b"USVG\x01short", 10.0)
    text = view.render(10.5, "header")
    assert "last error: grid: truncated at byte offset 10: the header needs" in text
    row = next(line for line in text.splitlines() if line.startswith("usv/v/perception/drivable_grid"))
    assert row.split()[-1] == "1"  # the BAD column counts it
    assert key_expression("detections", "usv/*/perception") == "usv/*/perception/detections"
    assert key_expression("usv/a/b/**", "ignored") == "usv/a/b/**"


def test_view_says_how_many_detections_even_none_and_tells_skipped_from_lost() -> None:
    view = Watch()
    empty = DetectionsMsg(4, TimeStamp(1, 2), 17, [8, 9], {"total": 80.0}, [], [])
    view.receive("usv/v/perception/detections", encode_detections(empty), 10.0)
    status = StatusMsg(1, TimeStamp(1, 2), "v", "ok", [], {}, skipped={"perception.skipped_camera": 40},
                       lost={"publisher.dropped_perception": 2})
    view.receive("usv/v/perception/status", encode_status(status), 10.0)
    text = view.render(10.5, "header")
    assert "detections seq 4: camera frame 17, radar frames [8, 9], latency 80 ms: 0 detections" in text
    assert "  skipped (by design): perception.skipped_camera 40" in text
    assert "  lost: publisher.dropped_perception 2" in text

"""`usv-edge run`: start-up refuses a bad configuration or model with a message naming the file and
field (before spawning anything); the live status line reports what the processes publish."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest
from helpers import free_port, subscriber_session

from edge_runtime import config as config_module
from edge_runtime.cli import main as usv_edge
from edge_runtime.config import config_from_toml
from edge_runtime.interfaces.messages import decode_detections, decode_status
from edge_runtime.mavlink.sim_autopilot import SIM_ORIGIN_DEG
from edge_runtime.precision import choose_precision
from edge_runtime.runtime import preflight
from edge_runtime.runtime.processes import ProcessSpec
from edge_runtime.runtime.shm import SHM_DIR
from edge_runtime.runtime.supervisor import Supervisor
from edge_runtime.run import status_line


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    code = usv_edge(["run", *argv])
    return code, capsys.readouterr().err


@pytest.mark.parametrize("text, message", [
    ('[perception]\nthreads = "two"\n', 'perception.threads: expected an integer from 1 to 64, got "two"'),
    ("[mavlink]\nyaw_deg = nan\n", "mavlink.yaw_deg: expected a number from -360 to 360 (finite"),
    ("[zenoh]\nlisten = ['tcp/127.0.0.1:99999']\n", "zenoh.listen: expected a list of zenoh endpoints"),
    ('[mavlink]\nurl = "udpout:192.168.2.1:14550"\nsim_autopilot = true\n',
     "mavlink.sim_autopilot: true plays the autopilot on this computer and needs a loopback UDP mavlink.url"),
])
def test_bad_config_stops_start_up_naming_file_and_field(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                         text: str, message: str) -> None:
    config = tmp_path / "boat.toml"
    config.write_text(text)
    code, err = run_cli(capsys, "--config", str(config))
    assert code == 2
    assert err.count("\n") == 1 and f"{config}: {message}" in err  # one line, naming file and field
    assert not list(SHM_DIR.glob(f"usv-usv_pid{os.getpid()}-*"))  # nothing was started (by this process)


def test_missing_bundled_model_says_how_to_get_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    absent = tmp_path / "asy-vrnet-nano-synthetic.onnx"  # an install that lost the package data
    monkeypatch.setattr(config_module, "BUNDLED_MODEL", absent)
    monkeypatch.setattr(preflight, "BUNDLED_MODEL", absent)
    code, err = run_cli(capsys, "--duration", "1")
    assert code == 2
    assert "asy-vrnet-nano-synthetic.onnx is not installed" in err and "usv-train export" in err


def test_corrupt_model_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = tmp_path / "broken.onnx"
    model.write_bytes(b"\x08\x07 this is not a protobuf model")
    code, err = run_cli(capsys, "--model", str(model))
    assert code == 2 and f"--model: {model}" in err and "cannot load" in err
    code, err = run_cli(capsys, "--model", str(tmp_path / "absent.onnx"))
    assert code == 2 and "absent.onnx: no such model file" in err


def test_missing_replay_folder_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "replay.toml"
    config.write_text('[camera]\ndriver = "replay"\n[radar]\ndriver = "replay"\n[camera.replay]\npath = "gone"\n')
    code, err = run_cli(capsys, "--config", str(config))
    assert code == 2 and f"{config}: camera.replay.path: {tmp_path / 'gone'}: no such folder" in err


@pytest.mark.parametrize("mavlink,field", [
    ('url = "udp:127.0.0.1:14550"', "mavlink.url = 'udp:127.0.0.1:14550': not a link this bridge opens"),
    ("max_distance_m = 700.0", "[mavlink]: max_distance_m 700.0 is too far"),
    ('signing_key_file = "absent.key"', "mavlink.signing_key_file = 'KEY': no such file; make one with"),
    ('signing_key_file = "open.key"', "mavlink.signing_key_file = 'KEY': refusing a key that group or others"),
])
def test_bad_mavlink_section_stops_start_up_naming_the_field(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                             mavlink: str, field: str) -> None:
    key = tmp_path / "open.key"
    key.write_bytes(bytes(32))
    key.chmod(0o644)
    config = tmp_path / "boat.toml"
    config.write_text(f"[mavlink]\nenabled = true\n{mavlink}\n")
    named = mavlink.split('"')[1] if '"' in mavlink else ""
    code, err = run_cli(capsys, "--config", str(config), "--model", str(tmp_path / "absent.onnx"))
    assert code == 2
    assert f"{config}: {field.replace('KEY', str(tmp_path / named))}" in err
    assert "no such model file" not in err  # stopped before the model check
    assert not list(SHM_DIR.glob(f"usv-usv_pid{os.getpid()}-*"))  # nothing was started (by this process)


def test_disabled_mavlink_section_is_not_checked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "boat.toml"
    config.write_text('[mavlink]\nenabled = false\nurl = "udp:127.0.0.1:14550"\n')
    code, err = run_cli(capsys, "--config", str(config), "--model", str(tmp_path / "absent.onnx"))
    assert code == 2 and "absent.onnx: no such model file" in err and "mavlink.url" not in err


def test_help_teaches_the_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        usv_edge(["run", "--help"])
    text = capsys.readouterr().out
    assert "tcp/127.0.0.1:7447" in text and "udpout:127.0.0.1:14550" in text and "--model" in text


def test_status_line_reports_rates_and_health() -> None:
    config = config_from_toml('[camera]\nwidth = 96\nheight = 54\n[camera.sim]\ncamera_hz = 10.0\nradar_hz = 5.0\n'
                              '[supervisor]\nheartbeat_timeout_s = 30.0\n')
    supervisor = Supervisor(config, f"test_{uuid.uuid4().hex[:10]}",
                            [ProcessSpec("sensors", "edge_runtime.drivers.process:main", True, lambda c: True)])
    supervisor.start()
    try:
        line = ""
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            supervisor.poll()
            line = status_line(supervisor, 3)
            if re.match(r"   3 s \| ok \| camera 1\d\.\d Hz", line):
                break
            time.sleep(0.2)
        rates = re.match(r"   3 s \| ok \| camera (\S+) Hz radar (\S+) Hz \| ", line)
        assert rates, line
        # rates over the last second: a busy machine bunches frames after a stall (11.1 Hz seen)
        assert float(rates[1]) == pytest.approx(10, abs=2.0) and float(rates[2]) == pytest.approx(5, abs=1.5)
        # no perception here, so nothing skipped by design; lost only if the busy machine stalled the sim
        assert re.search(r" \| skipped 0 lost \d+ \| restarts \d+$", line), line
        os.kill(supervisor.processes()["sensors"]["pid"], signal.SIGKILL)
        # failed as soon as the process is known dead, not after the heartbeat timeout (30 s away)
        line = ""
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not line.startswith("   4 s | failed (sensors: down ("):
            line = status_line(supervisor, 4)
            time.sleep(0.02)
        assert line.startswith("   4 s | failed (sensors: down ("), line
    finally:
        supervisor.stop()


def test_usv_edge_run_is_the_console_script() -> None:
    result = subprocess.run([sys.executable, "-m", "edge_runtime.cli", "run", "--duration", "0"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "--duration must be positive" in result.stderr


def test_embedded_default_runs_the_sim_world_with_the_bundled_model(tmp_path: Path) -> None:
    """What `make run` runs, with the zenoh and MAVLink ports moved off 7447 and 14550: the live
    synthetic world through the bundled model, the bridge talking to the simulated autopilot,
    detections on zenoh placed by its pose, a status line every second reaching "ok", a clean stop."""
    port = free_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        mavlink_port = probe.getsockname()[1]
    config = tmp_path / "ports.toml"
    # stale_ms: on a loaded machine perception's p99 crosses the 450 ms bound and the feed is honestly
    # stale for a while (the bound itself: tests/test_mavlink_bridge.py); here the path must reach ok
    config.write_text(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n'
                      f'[mavlink]\nurl = "udpout:127.0.0.1:{mavlink_port}"\nsim_autopilot = true\nstale_ms = 2000\n')
    process = subprocess.Popen([sys.executable, "-m", "edge_runtime.cli", "run", "--config", str(config),
                                "--duration", "120"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(process.stdout), daemon=True).start()  # status lines as they come
    seen = 0
    placed: list[float] = []  # latitudes of detections the simulated autopilot's pose placed
    statuses_seen: list = []
    ok_line = re.compile(r"^ +\d+ s \| ok \| camera \d")
    try:
        with subscriber_session(port) as session:
            samples = session.declare_subscriber("usv/usv/perception/detections")
            statuses = session.declare_subscriber("usv/usv/perception/status")
            deadline = time.monotonic() + 100  # about 20 s on an idle two-core machine, 40 on a loaded one
            while time.monotonic() < deadline and process.poll() is None and not (
                    seen >= 5 and placed and any(ok_line.match(line) for line in list(lines))
                    and any(status.model for status in statuses_seen)):
                while (status := statuses.try_recv()) is not None:
                    statuses_seen.append(decode_status(status.payload.to_bytes()))
                sample = samples.try_recv()
                if sample is None:
                    time.sleep(0.05)
                    continue
                message = decode_detections(sample.payload.to_bytes())
                seen += bool(message.detections)
                placed += [d.lat for d in message.detections if d.lat is not None and message.vessel_pose is not None]
        process.send_signal(signal.SIGTERM)
        _, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    out = "".join(lines)
    assert process.returncode == 0, err[-2000:]
    assert seen >= 5, f"only {seen} detections messages held a detection; stderr:\n{err[-2000:]}"
    # precision = "auto": the file chosen for this CPU, and why, in the status
    expected = choose_precision("auto", config_module.BUNDLED_MODEL).describe()
    models = [status.model for status in statuses_seen if status.model]
    assert models and models[-1] == expected, (models[-1:], expected)
    # the whole MAVLink path: the simulated autopilot heard, named so, its pose on the detections
    assert placed and all(abs(lat - SIM_ORIGIN_DEG[0]) < 0.01 for lat in placed), placed[:5]
    components = statuses_seen[-1].components
    assert components["sim_autopilot"].state == "ok" and "simulated autopilot" in components["sim_autopilot"].reason
    # overall health ok once perception keeps up (degraded before, with its reason in brackets), and
    # from then on the autopilot is never what is missing
    first_ok = next((i for i, line in enumerate(lines) if ok_line.match(line)), None)
    assert first_ok is not None, out[-2000:]
    assert not [line for line in lines[first_ok:] if "(simulated) not heard" in line or "sim_autopilot:" in line]

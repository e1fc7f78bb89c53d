"""[dashboard], [recorder] and the mcap driver in the configuration and the process table: off in
the embedded default, on in the vessel example, never critical; mistakes name the field."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from edge_runtime.config import ConfigError, config_from_toml, load_config
from edge_runtime.dashboards.process import NICENESS
from edge_runtime.runtime.processes import enabled_processes

EXAMPLE = Path(__file__).resolve().parents[1] / "deploy" / "config" / "usv-edge.example.toml"


def test_views_are_off_by_default_and_on_in_the_vessel_example_and_never_critical() -> None:
    assert {"dashboard", "recorder"}.isdisjoint(s.name for s in enabled_processes(load_config(None)))
    vessel = {s.name: s for s in enabled_processes(load_config(EXAMPLE))}
    assert not vessel["dashboard"].critical and not vessel["recorder"].critical
    assert load_config(EXAMPLE).recorder.out == "/var/lib/usv-edge/recordings"


@pytest.mark.parametrize("text,message", [
    ('[dashboard]\ntls_cert = "c.pem"', "t.toml: dashboard.tls_key: tls_cert and tls_key go together"),
    ("[dashboard]\nweb_port = 70000", "t.toml: dashboard.web_port: expected an integer from 0 to 65535"),
    ("[recorder]\ncamera_hz = -1", "t.toml: recorder.camera_hz: expected a number from 0 to 30"),
    ("[recorder]\nbudget_mb = 0", "t.toml: recorder.budget_mb: expected a number >= 1"),
    ('[camera]\ndriver = "mcap"\n[radar]\ndriver = "mcap"', "t.toml: camera.mcap.path: required by camera.driver"),
    ('[camera]\ndriver = "mcap"', 't.toml: radar.driver: camera.driver = "mcap" delivers radar too'),
])
def test_mistakes_name_the_field(text: str, message: str) -> None:
    with pytest.raises(ConfigError) as error:
        config_from_toml(text, "t.toml")
    assert str(error.value).startswith(message)


def test_replay_of_a_missing_recording_says_which_path(tmp_path: Path) -> None:
    result = subprocess.run([str(Path(sys.executable).parent / "usv-edge"), "replay", str(tmp_path / "nothing")],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert f"{tmp_path / 'nothing'}: no such file or folder" in result.stderr


def test_the_recorder_process_reports_a_folder_it_cannot_write_as_degraded(tmp_path: Path) -> None:
    """The real process under the supervisor: a recording it cannot keep is a reason, not a crash loop."""
    from helpers import free_port, new_instance, wait_until

    from edge_runtime.runtime.health import read_health
    from edge_runtime.runtime.shm import unlink_instance
    from edge_runtime.runtime.supervisor import Supervisor

    (tmp_path / "a-file").write_text("not a folder")
    out = tmp_path / "a-file" / "recordings"
    config = config_from_toml(f'[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n[recorder]\nenabled = true\n'
                              f'out = "{out}"\n', "t.toml")
    instance = new_instance()
    supervisor = Supervisor(config, instance, [s for s in enabled_processes(config) if s.name == "recorder"])
    try:
        supervisor.start()

        def degraded() -> dict | None:
            supervisor.poll()
            record = read_health(instance, ["recorder"])["recorder"]
            return record if record and record.state == "degraded" else None

        record = wait_until(degraded, 90, "the recorder saying it cannot record")
        assert record.reason.startswith(f"cannot write in {out}")
        assert supervisor.processes()["recorder"]["restarts"] == 0
        pid = supervisor.processes()["recorder"]["pid"]  # it runs behind perception when the CPU is short
        assert os.getpriority(os.PRIO_PROCESS, pid) == min(19, os.getpriority(os.PRIO_PROCESS, 0) + NICENESS)
    finally:
        supervisor.stop()
        unlink_instance(instance)


def test_with_tls_options_the_foxglove_server_speaks_wss_only(tmp_path: Path) -> None:
    """[dashboard] tls_cert / tls_key pass through to the server: a client trusting the CA gets the
    server's hello over wss://, a plain ws:// client gets nothing."""
    import asyncio
    import json
    import ssl

    import websockets
    from helpers import free_port
    from test_zenoh_tls import make_certificates

    from edge_runtime.config import DashboardConfig
    from edge_runtime.dashboards.feed import RuntimeFeed
    from edge_runtime.dashboards.process import Dashboard

    certs = make_certificates(tmp_path)
    port = free_port()
    section = DashboardConfig(True, "127.0.0.1", port, str(certs / "vessel-cert.pem"), str(certs / "vessel-key.pem"),
                              "127.0.0.1", 0)

    async def hello(url: str, context: ssl.SSLContext | None) -> dict:
        async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], ssl=context, open_timeout=10) as socket:
            return json.loads(await asyncio.wait_for(socket.recv(), 10))

    with RuntimeFeed([f"tcp/127.0.0.1:{free_port()}"], "usv/nobody/perception") as feed:
        dashboard = Dashboard(feed, section)
        try:
            trusting = ssl.create_default_context(cafile=str(certs / "ca.pem"))
            assert asyncio.run(hello(f"wss://127.0.0.1:{port}", trusting))["op"] == "serverInfo"
            with pytest.raises((OSError, websockets.exceptions.WebSocketException, asyncio.TimeoutError)):
                asyncio.run(hello(f"ws://127.0.0.1:{port}", None))
        finally:
            dashboard.close()

"""systemd/usv-edge.service: what it promises, checked by systemd-analyze itself."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from edge_runtime.config import config_from_toml

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "usv-edge.service"
INSTALLED_EXEC = "/opt/usv-edge/venv/bin/usv-edge"


def systemd_analyze() -> str:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.fail("systemd-analyze is missing: `make test` installs it as root (apt-get install systemd); "
                    "or install the systemd package yourself")
    return tool


def unit_sections() -> dict[str, dict[str, list[str]]]:
    """Section -> key -> every value (DeviceAllow and friends repeat)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            current = sections.setdefault(line.strip("[]"), {})
            continue
        key, _, value = line.partition("=")
        current.setdefault(key, []).append(value)
    return sections


def test_the_unit_says_what_the_runtime_relies_on() -> None:
    unit, service = unit_sections()["Unit"], unit_sections()["Service"]
    assert service["Type"] == ["notify"] and service["Restart"] == ["on-failure"]
    assert re.fullmatch(r"\d+s?", service["WatchdogSec"][0])
    # the supervisor's own recovery of a hung critical process (heartbeat timeout, then the longest
    # restart delay, then a restart) must fit in WatchdogSec, or systemd kills a runtime that is healing
    supervisor = config_from_toml("").supervisor
    assert int(service["WatchdogSec"][0].rstrip("s")) > supervisor.heartbeat_timeout_s + supervisor.max_backoff_s + 5
    assert unit["StartLimitIntervalSec"] == ["0"]  # never a failed unit: the sensors may come back
    assert service["User"] == ["usv-edge"] and set(service["SupplementaryGroups"][0].split()) == {"video", "dialout"}
    assert service["ProtectSystem"] == ["strict"] and service["NoNewPrivileges"] == ["yes"]
    assert set(service["ReadWritePaths"][0].split()) == {"/var/lib/usv-edge", "/var/log/usv-edge"}
    assert service["DevicePolicy"] == ["closed"]
    allowed = {value.split()[0] for value in service["DeviceAllow"]}
    assert {"char-video4linux", "char-ttyUSB", "char-ttyACM"} <= allowed
    assert "PrivateDevices" not in service, "PrivateDevices=yes would hide the cameras and serial ports"
    assert service["ExecStart"][0].startswith(INSTALLED_EXEC + " run --config /etc/usv-edge/")


def test_systemd_analyze_verify_is_clean(tmp_path: Path) -> None:
    # ExecStart must exist for verify: point it at this checkout's console script
    unit = tmp_path / "usv-edge.service"
    unit.write_text(UNIT.read_text().replace(INSTALLED_EXEC, str(Path(sys.executable).parent / "usv-edge")))
    result = subprocess.run([systemd_analyze(), "verify", "--man=no", str(unit)], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0 and not result.stderr.strip(), result.stderr


def test_systemd_analyze_security_rates_it_4_or_lower() -> None:
    result = subprocess.run([systemd_analyze(), "security", "--offline=yes", "--threshold=40", str(UNIT)],
                            capture_output=True, text=True, timeout=60)
    level = re.search(r"Overall exposure level for \S+: (\d+\.\d)", result.stdout)
    assert level is not None, result.stdout + result.stderr
    assert float(level.group(1)) <= 4.0 and result.returncode == 0, result.stdout

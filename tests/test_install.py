"""deploy/install.sh into a temporary prefix: layout, idempotence, the installed unit verified by
systemd-analyze, and uninstall (keeping, then purging, config and models)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "deploy" / "install.sh"
pytestmark = pytest.mark.timeout(300)


def install(prefix: Path, wheel: Path, *extra: str) -> subprocess.CompletedProcess:
    """The real script, as a vessel runs it, but under a prefix and from a prebuilt wheel without
    dependencies (they are this venv's; fetching them is pip's job, not what is tested here)."""
    return subprocess.run(
        ["bash", str(SCRIPT), "--prefix", str(prefix), "--source", str(wheel), "--python", sys.executable,
         "--pip-args", "--no-deps --no-index", *extra],
        capture_output=True, text=True, timeout=240, env={**os.environ, "PIP_NO_INPUT": "1"},
    )


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """usv-edge as a wheel, built from a copy so the checkout gets no build/ folder."""
    work = tmp_path_factory.mktemp("wheel")
    source = work / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", "*.pyc")
    for name in ("edge_runtime", "training"):
        shutil.copytree(REPO / name, source / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, source / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                    "-w", str(work), str(source)], check=True, capture_output=True, timeout=240)
    return next(work.glob("usv_edge-*.whl"))


@pytest.fixture(scope="module")
def installed(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, Path]]:
    prefix = tmp_path_factory.mktemp("vessel") / "root"
    result = install(prefix, wheel)
    assert result.returncode == 0, result.stdout + result.stderr
    yield prefix, wheel


def test_install_lays_out_the_vessel(installed: tuple[Path, Path]) -> None:
    prefix, _ = installed
    venv = prefix / "opt/usv-edge/venv"
    located = subprocess.run([str(venv / "bin/python"), "-c", "import edge_runtime; print(edge_runtime.__file__)"],
                             capture_output=True, text=True, check=True, cwd=prefix)  # not this checkout
    assert Path(located.stdout.strip()).is_relative_to(venv), "usv-edge is installed into its own venv"
    assert (venv / "bin/usv-edge").is_file()
    shipped = Path(located.stdout.strip()).parent / "models"
    for name in ("asy-vrnet-nano-synthetic.onnx", "asy-vrnet-nano-synthetic.int8.onnx"):  # the demo models
        assert (shipped / name).read_bytes() == (REPO / "edge_runtime/models" / name).read_bytes(), name
    config = prefix / "etc/usv-edge/usv-edge.toml"
    assert config.read_text() == (REPO / "deploy/config/usv-edge.example.toml").read_text().replace(
        "/etc/usv-edge", str(prefix / "etc/usv-edge")).replace("/var/lib/usv-edge", str(prefix / "var/lib/usv-edge"))
    assert oct(config.stat().st_mode & 0o777) == "0o640"
    for folder in ("var/lib/usv-edge/models", "var/log/usv-edge"):
        assert (prefix / folder).is_dir()
    for example in ("zenoh/vessel-router.json5", "zenoh/shore-router.json5", "autopilot/ardupilot-rover-boat.parm",
                    "autopilot/px4-usv-edge.params", "doc/vessel-install.md"):
        assert (prefix / "opt/usv-edge/share" / example).is_file(), example
    unit = (prefix / "etc/systemd/system/usv-edge.service").read_text()
    assert f"ExecStart={venv}/bin/usv-edge run --config {prefix}/etc/usv-edge/usv-edge.toml" in unit
    for path in ("/opt/usv-edge", "/etc/usv-edge", "/var/lib/usv-edge", "/var/log/usv-edge"):
        assert unit.count(path) == unit.count(f"{prefix}{path}"), f"{path} left pointing outside the prefix"


def test_the_installed_unit_passes_systemd_analyze_verify(installed: tuple[Path, Path]) -> None:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.fail("systemd-analyze is missing: `make test` installs it as root (apt-get install systemd)")
    unit = installed[0] / "etc/systemd/system/usv-edge.service"
    result = subprocess.run([tool, "verify", "--man=no", str(unit)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and not result.stderr.strip(), result.stderr


def test_reinstall_keeps_an_edited_config_then_uninstall_and_purge(installed: tuple[Path, Path]) -> None:
    prefix, wheel = installed
    config = prefix / "etc/usv-edge/usv-edge.toml"
    config.write_text(config.read_text().replace('name = "usv1"', 'name = "harbour_tug"'))
    model = prefix.parent / "demo.onnx"
    model.write_bytes(b"not really a model")
    again = install(prefix, wheel, "--model", str(model))
    assert again.returncode == 0, again.stdout + again.stderr
    assert "created the virtualenv" not in again.stdout, "the venv is reused"
    assert 'name = "harbour_tug"' in config.read_text(), "an edited config is never overwritten"
    example = (prefix / "etc/usv-edge/usv-edge.toml.example").read_text()
    assert 'name = "usv1"' in example and "kept your" in again.stdout, "the current example lies beside it"
    assert (prefix / "var/lib/usv-edge/models/demo.onnx").read_bytes() == b"not really a model"

    removed = subprocess.run(["bash", str(SCRIPT), "--prefix", str(prefix), "--uninstall"],
                             capture_output=True, text=True, timeout=60)
    assert removed.returncode == 0, removed.stderr
    assert not (prefix / "opt/usv-edge").exists() and not (prefix / "etc/systemd/system/usv-edge.service").exists()
    assert config.is_file() and (prefix / "var/lib/usv-edge/models/demo.onnx").is_file()

    purged = subprocess.run(["bash", str(SCRIPT), "--prefix", str(prefix), "--uninstall", "--purge"],
                            capture_output=True, text=True, timeout=60)
    assert purged.returncode == 0, purged.stderr
    for gone in ("etc/usv-edge", "var/lib/usv-edge", "var/log/usv-edge"):
        assert not (prefix / gone).exists(), gone


def test_bad_options_are_refused_with_help() -> None:
    result = subprocess.run(["bash", str(SCRIPT), "--frobnicate"], capture_output=True, text=True, timeout=30)
    assert result.returncode == 2 and "--help" in result.stderr
    result = subprocess.run(["bash", str(SCRIPT), "--purge"], capture_output=True, text=True, timeout=30)
    assert result.returncode == 2 and "--uninstall" in result.stderr
    result = subprocess.run(["bash", str(SCRIPT), "--help"], capture_output=True, text=True, timeout=30)
    assert result.returncode == 0 and "/etc/usv-edge/usv-edge.toml" in result.stdout and "--prefix" in result.stdout


def test_zenoh_router_examples_are_valid_zenoh_configs_with_tls_and_access_control() -> None:
    for name in ("vessel-router.json5", "shore-router.json5"):
        config = zenoh.Config.from_json5((REPO / "deploy/zenoh" / name).read_text())  # zenoh's own strict parser
        assert json.loads(config.get_json("mode")) == "router"
        assert json.loads(config.get_json("scouting/multicast/enabled")) is False
        tls = json.loads(config.get_json("transport/link/tls"))
        assert tls["root_ca_certificate"] and tls["verify_name_on_connect"] is True
        acl = json.loads(config.get_json("access_control"))
        assert acl["enabled"] is True and acl["default_permission"] == "deny"
        published = [r for r in acl["rules"] if "put" in r["messages"] and "ingress" in r["flows"]]
        assert all(r["key_exprs"] == ["usv/*/perception/**"] for r in published)
    vessel = json.loads(zenoh.Config.from_json5((REPO / "deploy/zenoh/vessel-router.json5").read_text())
                        .get_json("transport/link/tls"))
    assert vessel["enable_mtls"] is True and vessel["listen_certificate"]


def test_autopilot_parameter_files_set_the_obstacle_feed_up() -> None:
    params = {}
    steps = ("ardupilot-rover-boat.parm", "ardupilot-rover-boat-after-reboot.parm")  # loaded in this order
    lines = [line for step in steps for line in (REPO / "deploy/autopilot" / step).read_text().splitlines()]
    for number, line in enumerate(lines, 1):
        if line.strip() and not line.startswith("#"):
            name, value = line.split()
            assert re.fullmatch(r"[A-Z][A-Z0-9_]*", name), f"line {number}: {line!r}"
            params[name] = float(value)  # a value that is not a number fails here
    assert params["PRX1_TYPE"] == 2 and params["OA_TYPE"] == 1
    assert int(params["AVOID_ENABLE"]) & 2, "AVOID_ENABLE must include proximity (bit 1)"
    assert params["AVOID_MARGIN"] >= 2 and params["SERIAL2_PROTOCOL"] == 2 and params["SERIAL2_BAUD"] == 921
    assert params["PRX1_YAW_CORR"] == 0, "the bridge already applies the mounting yaw"
    px4 = [line.split("\t") for line in (REPO / "deploy/autopilot/px4-usv-edge.params").read_text().splitlines()
           if line and not line.startswith("#")]
    assert all(len(fields) == 5 for fields in px4)
    assert {fields[2] for fields in px4} >= {"MAV_1_CONFIG", "MAV_1_MODE", "SER_TEL2_BAUD", "CP_DIST"}

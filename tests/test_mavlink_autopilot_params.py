"""The ArduPilot parameter files in deploy/autopilot/: every name one the current firmware knows,
in the load order its parameters need (step 2 holds what exists only after step 1 and a reboot)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from edge_runtime.config import config_from_toml

REPO = Path(__file__).resolve().parents[1]
STEP_1 = REPO / "deploy/autopilot/ardupilot-rover-boat.parm"
STEP_2 = REPO / "deploy/autopilot/ardupilot-rover-boat-after-reboot.parm"
NAMES_FILE = Path(__file__).parent / "data/ardupilot-rover-param-names.txt"
# Names the firmware's list cannot show, and why. Each must stay absent from the list: once a newer list
# holds it, it is checked like the rest and leaves this table.
NOT_IN_SITL = {
    "BRD_SER2_RTSCTS": "flow control exists on flight-controller boards, not in SITL",
    "OA_BR_LOOKAHEAD": "BendyRuler's settings are created at boot once OA_TYPE = 1; the list was taken without them",
}


def parameters(path: Path) -> dict[str, float]:
    params = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip() and not line.startswith("#"):
            name, value = line.split()
            assert re.fullmatch(r"[A-Z][A-Z0-9_]*", name), f"{path.name} line {number}: {line!r}"
            assert name not in params, f"{path.name} line {number}: {name} set twice"
            params[name] = float(value)
    return params


def firmware_names() -> tuple[set[str], tuple[str, ...]]:
    text = NAMES_FILE.read_text()
    groups = re.search(r"^# groups: (.*)$", text, re.MULTILINE)[1].split()
    return {line for line in text.splitlines() if line and not line.startswith("#")}, tuple(groups)


@pytest.mark.parametrize("path", [STEP_1, STEP_2], ids=lambda p: p.name)
def test_every_name_is_known_to_current_ardupilot(path: Path) -> None:
    known, groups = firmware_names()
    for name in parameters(path):
        assert name.startswith(groups), f"{path.name}: {name}: its group is not in {NAMES_FILE.name}; copy it there"
        if name in NOT_IN_SITL:
            assert name not in known, f"{name} is in the firmware's list now: drop it from NOT_IN_SITL"
            continue
        assert name in known, f"{path.name}: {name} is not a parameter of current ArduPilot Rover"


def test_the_names_of_before_4_7_are_gone_from_the_firmware_and_the_files() -> None:
    known, _ = firmware_names()
    old = {"SR2_EXTRA1", "SR2_POSITION", "SYSID_THISMAV"}
    assert not old & known and {"MAV3_EXTRA1", "MAV3_POSITION", "MAV_SYSID"} <= known
    assert not old & (set(parameters(STEP_1)) | set(parameters(STEP_2)))


def test_step_1_enables_what_step_2_configures() -> None:
    first, second = parameters(STEP_1), parameters(STEP_2)
    assert first["PRX1_TYPE"] == 2 and first["OA_TYPE"] == 1, "the enabling parameters come first"
    assert all(name.startswith(("PRX1_", "OA_BR_")) for name in second), "step 2: what exists after the reboot"
    assert not {n for n in first if n.startswith("OA_BR_") or (n.startswith("PRX1_") and n != "PRX1_TYPE")}
    assert first["MAV_SYSID"] == config_from_toml("").mavlink.autopilot_system, "the id the bridge accepts"

"""Configuration: the default and the documented example load; every mistake names the file and the field."""

from __future__ import annotations

import pickle
from pathlib import Path

import pytest

from edge_runtime.config import BUNDLED_MODEL, ConfigError, load_config

EXAMPLE = Path(__file__).resolve().parents[1] / "deploy" / "config" / "usv-edge.example.toml"


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "vessel.toml"
    path.write_text(text)
    return path


def test_embedded_default_runs_the_sim_with_the_bundled_model() -> None:
    config = load_config(None)
    assert (config.camera.driver, config.radar.driver) == ("sim", "sim")
    assert config.zenoh.mode == "peer" and config.zenoh.listen == ("tcp/127.0.0.1:7447",)
    assert config.zenoh.multicast_scouting is False
    assert config.zenoh.prefix == "usv/usv/perception"
    assert config.mavlink.enabled and config.mavlink.url == "udpout:127.0.0.1:14550"
    assert config.model_path() == BUNDLED_MODEL
    assert pickle.loads(pickle.dumps(config)) == config  # spawned processes receive it pickled


def test_documented_example_loads(tmp_path: Path) -> None:
    config = load_config(EXAMPLE)
    assert config.origin == str(EXAMPLE)
    assert (config.camera.driver, config.radar.driver) == ("opencv", "ti_mmwave")
    assert config.zenoh.prefix == "usv/usv1/perception"
    assert config.camera.calib == str(EXAMPLE.parent / "calib" / "camera_radar.txt")  # relative to the file
    assert config.mavlink.url == "/dev/ttyTHS1,921600"


def test_a_file_states_only_what_differs(tmp_path: Path) -> None:
    config = load_config(write(tmp_path, '[perception]\nthreads = 4\nmodel = "models/m.onnx"\n[grid]\ncell_m = 1\n'))
    assert config.perception.threads == 4 and config.grid.cell_m == 1.0 and isinstance(config.grid.cell_m, float)
    assert config.model_path() == tmp_path / "models" / "m.onnx"
    assert config.camera == load_config(None).camera


@pytest.mark.parametrize("text,message", [
    ('[perception]\nthreads = "two"', 'vessel.toml: perception.threads: expected an integer from 1 to 64, got "two"'),
    ("[perception]\nthreads = 0", "vessel.toml: perception.threads: expected an integer from 1 to 64, got 0"),
    ("[perception]\nthread = 2", 'vessel.toml: perception.thread: unknown key; did you mean "threads"?'),
    ("[camera.sim]\nsed = 1", "vessel.toml: camera.sim.sed: unknown key"),
    ("[cameras]\ndriver = 'sim'", "vessel.toml: cameras: unknown key"),
    ("[mavlink]\nenabled = 1", "vessel.toml: mavlink.enabled: expected true or false, got 1"),
    ("[zenoh]\nmode = 'peers'", 'vessel.toml: zenoh.mode: expected one of "peer", "client", "router", got "peers"'),
    ("[zenoh]\nlisten = 'tcp/127.0.0.1:7447'", "vessel.toml: zenoh.listen: expected a list of zenoh endpoints"),
    ("[grid]\ncell_m = -0.5", "vessel.toml: grid.cell_m: expected a number > 0, got -0.5"),
    ("[perception]\nconf_threshold = 1.5", "perception.conf_threshold: expected a number from 0 to 1, got 1.5"),
    ("camera = 3", "vessel.toml: camera: expected a table ([camera]), got 3"),
    ("[camera]\ndriver = 'opencv'", 'vessel.toml: radar.driver: "sim" radar comes with the sim camera'),
    ("[radar]\ndriver = 'ars548'", 'vessel.toml: radar.driver: camera.driver = "sim" delivers radar too'),
    ("[camera]\ndriver = 'replay'\n[radar]\ndriver = 'replay'", "vessel.toml: camera.replay.path: required"),
    ("[camera.sim]\nconditions = ['nite']", "vessel.toml: camera.sim.conditions: unknown condition 'nite'"),
    ("[supervisor]\nmax_backoff_s = 0.1", "vessel.toml: supervisor.max_backoff_s: must be >= "),
    ("[vessel]\nname = 'my boat'", "vessel.toml: vessel.name: expected a name of letters"),
    ("[perception\nthreads = 2", "vessel.toml: not valid TOML: "),
    # values that used to start and then crash-loop, or start a runtime that misbehaves
    ("[mavlink]\nyaw_deg = nan", "vessel.toml: mavlink.yaw_deg: expected a number from -360 to 360 (finite: inf and nan"),
    ("[camera.replay]\nspeed = inf", "vessel.toml: camera.replay.speed: expected a number > 0 (finite: inf and nan"),
    ("[zenoh]\nlisten = ['tcp/127.0.0.1:99999']", "vessel.toml: zenoh.listen: expected a list of zenoh endpoints"),
    ("[zenoh]\nlisten = ['tcp/300.1.2.3:7447']", "vessel.toml: zenoh.listen: expected a list of zenoh endpoints"),
    ("[zenoh]\nconnect = ['tcp/127.0.0.1']", "vessel.toml: zenoh.connect: expected a list of zenoh endpoints"),
    ("[zenoh]\nprefix = 'usv/**'", "vessel.toml: zenoh.prefix: expected \"\" (= usv/<vessel.name>/perception) or a key"),
    ("[mavlink]\nstale_ms = 100000000", "vessel.toml: mavlink.stale_ms: expected an integer from 1 to 5000, got 100000000"),
    ("[perception]\nthreads = 100000", "vessel.toml: perception.threads: expected an integer from 1 to 64, got 100000"),
    ("[supervisor]\nheartbeat_timeout_s = 1e9", "vessel.toml: supervisor.heartbeat_timeout_s: expected a number > 0 and <= 60"),
])
def test_mistakes_name_the_file_and_the_field(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(ConfigError) as error:
        load_config(write(tmp_path, text))
    assert message in str(error.value)
    assert str(error.value).startswith(str(tmp_path / "vessel.toml"))


def test_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no_such.toml: no such configuration file"):
        load_config(tmp_path / "no_such.toml")

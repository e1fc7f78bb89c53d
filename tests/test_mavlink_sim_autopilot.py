"""The simulated autopilot and the bridge as real processes under the supervisor, on 127.0.0.1: the
bridge hears it, says it is simulated, reaches "ok", the pose georeferences detections, and the
simulated autopilot counts the obstacle feed; the configuration keeps it off any real link."""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import pytest
from helpers import new_instance, specs, wait_until
from test_mavlink_bridge import OBSTACLE_BEARING, OBSTACLE_RANGE, free_port, scene_frame

from edge_runtime.config import ConfigError, config_from_toml, loopback_udp
from edge_runtime.interfaces.health import HealthRecord
from edge_runtime.interfaces.pose import VesselPoseReader, georeference_detections
from edge_runtime.interfaces.messages import split_perception
from edge_runtime.mavlink.sim_autopilot import SIM_ORIGIN_DEG
from edge_runtime.runtime import streams
from edge_runtime.runtime.health import read_health
from edge_runtime.runtime.shm import unlink_instance
from edge_runtime.runtime.stamps import Stamp
from edge_runtime.runtime.supervisor import Supervisor

pytestmark = pytest.mark.timeout(150)


def start(tmp_path: Path, url: str, extra: str = "", names: tuple[str, ...] = ("mavlink", "sim_autopilot")
          ) -> Supervisor:
    config = config_from_toml(f'[mavlink]\nurl = "{url}"\nsim_autopilot = true\nhfov_deg = 90.0\n'
                              f"max_distance_m = 40.0\nstale_ms = 2000\n{extra}", str(tmp_path / "sim.toml"))
    supervisor = Supervisor(config, new_instance(), specs(*names))
    supervisor.start()
    return supervisor


def health_of(supervisor: Supervisor, name: str) -> HealthRecord | None:
    return read_health(supervisor.instance, [name])[name]


@pytest.mark.parametrize("bridge_side, signed", [("udpout", False), ("udpin", True)])
def test_the_bridge_hears_the_simulated_autopilot_and_says_so(tmp_path: Path, bridge_side: str, signed: bool) -> None:
    key = tmp_path / "signing.key"
    key.write_bytes(bytes(range(32)))
    key.chmod(0o600)
    supervisor = start(tmp_path, f"{bridge_side}:127.0.0.1:{free_port()}",
                       f'signing_key_file = "{key}"' if signed else "")
    perception = streams.open_writer(streams.PERCEPTION, supervisor.instance, supervisor.config)
    try:
        def bridge_ok() -> HealthRecord | None:
            stamp = Stamp.now(int(time.monotonic() * 1000))
            perception.write(scene_frame(stamp.seq, stamp), stamp)  # perception at ~20 Hz meanwhile
            supervisor.poll()
            bridge = health_of(supervisor, "mavlink")
            sim = health_of(supervisor, "sim_autopilot")
            done = (bridge is not None and bridge.state == "ok" and sim is not None
                    and sim.counters.get("obstacle_distance_received", 0) >= 20)
            return bridge if done else None

        bridge = wait_until(bridge_ok, 90, "the bridge ok with the simulated autopilot heard")
        assert bridge.reason == "autopilot system 1 component 1 (simulated) heard"
        assert bridge.extra["autopilot"] == "system 1 component 1 (simulated): heard"
        assert "timesync_rtt_ms" in bridge.extra  # TIMESYNC answered
        if signed:
            assert bridge.counters.get("signature_bad", 0) == 0
        sim = health_of(supervisor, "sim_autopilot")
        assert sim.state == "ok" and "simulated autopilot" in sim.reason and "not a real vehicle" in sim.reason
        assert sim.counters["timesync_answered"] >= 1 and sim.counters["commands_answered"] >= 2
        assert sim.extra["attitude_hz"] == sim.extra["global_position_int_hz"] == 5.0  # as the bridge asked
        nearest_m, nearest_deg = sim.extra["nearest_m_deg"]  # the buoy of the frames, in its sector
        assert nearest_m == pytest.approx(OBSTACLE_RANGE, rel=0.05)
        assert nearest_deg == pytest.approx(OBSTACLE_BEARING, abs=2 * 90.0 / 72)

        with VesselPoseReader(supervisor.instance) as reader:
            pose = wait_until(reader.latest, 10, "a pose in the vessel ring")
        assert pose.lat_deg == pytest.approx(SIM_ORIGIN_DEG[0], abs=0.01)  # moved north from the origin, a little
        assert pose.lon_deg == pytest.approx(SIM_ORIGIN_DEG[1], abs=1e-6) and pose.heading_deg == 0.0
        stamp = Stamp.now(0)
        detections_json, _ = split_perception(scene_frame(0, stamp))
        detection = json.loads(georeference_detections(detections_json, pose, time.monotonic_ns()))["detections"][0]
        assert detection["lat"] > pose.lat_deg and detection["lon"] > pose.lon_deg  # ahead and to starboard
    finally:
        supervisor.stop()
        perception.close()
        unlink_instance(supervisor.instance)


def test_a_port_another_program_holds_is_reported_not_shared(tmp_path: Path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:  # a ground station listening, say
        holder.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        holder.bind(("127.0.0.1", 0))
        port = holder.getsockname()[1]
        supervisor = start(tmp_path, f"udpout:127.0.0.1:{port}", names=("sim_autopilot",))
        try:
            sim = wait_until(lambda: (record := health_of(supervisor, "sim_autopilot")) is not None
                             and record.state == "degraded" and record, 60, "the simulated autopilot degraded")
            assert f"udpin:127.0.0.1:{port} is taken by another program" in sim.reason
        finally:
            supervisor.stop()
            unlink_instance(supervisor.instance)


@pytest.mark.parametrize("url, loopback", [
    ("udpout:127.0.0.1:14550", True), ("udpin:localhost:14550", True), ("udpout:127.0.0.53:9", True),
    ("udpout:192.168.2.1:14550", False), ("udpin:0.0.0.0:14550", False), ("tcp:127.0.0.1:5760", False),
    ("/dev/ttyUSB0,921600", False), ("udpout:autopilot.local:14550", False),
])
def test_only_a_loopback_udp_link_may_carry_the_simulated_autopilot(url: str, loopback: bool) -> None:
    assert loopback_udp(url) is loopback
    text = f'[mavlink]\nurl = "{url}"\nsim_autopilot = true\n'
    if loopback:
        assert config_from_toml(text).mavlink.sim_autopilot
    else:
        with pytest.raises(ConfigError, match=r"^boat.toml: mavlink.sim_autopilot: true plays the autopilot"):
            config_from_toml(text, "boat.toml")
        assert not config_from_toml(text.replace("true", "false"), "boat.toml").mavlink.sim_autopilot


def test_the_embedded_defaults_simulated_autopilot_stays_with_its_own_link() -> None:
    assert config_from_toml("").mavlink.sim_autopilot  # `make run`: simulated sensors, simulated autopilot
    assert config_from_toml("[mavlink]\nrate_hz = 5.0\n").mavlink.sim_autopilot
    # a file that points the bridge elsewhere (a vessel's serial port, SITL on the loopback) gets none
    for url in ("/dev/ttyTHS1,921600", "udpin:127.0.0.1:14550"):
        assert not config_from_toml(f'[mavlink]\nurl = "{url}"\n').mavlink.sim_autopilot

"""The runtime configuration: TOML in, typed frozen dataclasses out, every mistake named.

``load_config(path)`` lays the file over the embedded default (``edge_runtime/config/default.toml``,
the single place default values live), so a file only states what differs. Unknown keys, wrong
types and out-of-range values are ``ConfigError``s that name the file and the dotted field, e.g.
``vessel.toml: perception.threads: expected an integer >= 1, got "two"``. Relative paths in a file
are taken relative to that file's folder, so a config and its model can travel together.

The result is plain picklable data: the supervisor hands it to every spawned process.
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import ipaddress
import json
import math
import re
import tomllib
import typing
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

DEFAULT_CONFIG = Path(__file__).parent / "config" / "default.toml"
DEFAULT_ORIGIN = "<embedded default>"
BUNDLED_MODEL = Path(__file__).parent / "models" / "asy-vrnet-nano-synthetic.onnx"
COMBINED_DRIVERS = ("sim", "replay", "mcap")  # one source delivers camera and radar together


class ConfigError(ValueError):
    """A configuration mistake; the message names the file and the dotted field."""


@dataclass(frozen=True)
class Check:
    """A constraint on a value, and how to say what was expected when it fails."""

    expect: str
    valid: Callable[[Any], bool]


def at_least(low: float, word: str = "a number") -> Check:
    return Check(f"{word} >= {low:g}", lambda v: v >= low)


def above(low: float) -> Check:
    return Check(f"a number > {low:g}", lambda v: v > low)


def between(low: float, high: float, word: str = "a number") -> Check:
    return Check(f"{word} from {low:g} to {high:g}", lambda v: low <= v <= high)


def up_to(high: float, word: str = "a number") -> Check:
    """Positive and at most ``high``: the upper bounds keep absurd values (a 28-hour staleness bound,
    100,000 threads) from starting a runtime that then misbehaves."""
    return Check(f"{word} > 0 and <= {high:g}", lambda v: 0 < v <= high)


def one_of(*choices: str) -> Check:
    return Check("one of " + ", ".join(f'"{c}"' for c in choices), lambda v: v in choices)


def one_of_ints(*choices: int) -> Check:
    return Check("one of " + ", ".join(str(c) for c in choices), lambda v: v in choices)


INET_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")  # zenoh locators of the form PROTOCOL/HOST:PORT
HOST_NAME = re.compile(r"(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*")


def endpoint_ok(endpoint: str) -> bool:
    """A zenoh endpoint: PROTOCOL/ADDRESS, and for the IP protocols HOST:PORT with a port from 1 to
    65535 and a host that is an IPv4 address, a bracketed IPv6 address or a host name (what follows
    ``?`` or ``#`` is zenoh's metadata and configuration, not checked here)."""
    locator = re.split(r"[?#]", endpoint, maxsplit=1)[0]
    protocol, slash, address = locator.partition("/")
    if not slash or not address or not re.fullmatch(r"[a-z0-9-]+", protocol) or re.search(r"\s", address):
        return False
    if protocol not in INET_PROTOCOLS:
        return True
    host, colon, port = address.rpartition(":")
    if not colon or not port.isdigit() or not 1 <= int(port) <= 65535:
        return False
    try:
        if host.startswith("[") and host.endswith("]"):
            ipaddress.IPv6Address(host[1:-1])
        elif re.fullmatch(r"[0-9.]+", host):
            ipaddress.IPv4Address(host)
        else:
            return HOST_NAME.fullmatch(host) is not None
    except ValueError:
        return False
    return True


def concrete_key(prefix: str) -> bool:
    from edge_runtime.topics import check_prefix  # lazily: topics imports the message layer

    try:
        check_prefix(prefix)
    except ValueError:
        return False
    return True


NAME = Check("a name of letters, digits, '_' or '-'", lambda v: re.fullmatch(r"[A-Za-z0-9_-]+", v) is not None)
ENDPOINTS = Check('a list of zenoh endpoints such as "tcp/127.0.0.1:7447" (PROTOCOL/HOST:PORT, port 1 to 65535, '
                  'host an IP address, [IPv6] or a host name)', lambda v: all(endpoint_ok(e) for e in v))
PREFIX = Check('"" (= usv/<vessel.name>/perception) or a key expression without wildcards, e.g. '
               '"usv/vessel-1/perception"', lambda v: v == "" or concrete_key(v))
PATH = Check("a file or folder path (relative paths start at the config file's folder)", lambda v: True)
POSITIVE = above(0)
COUNT = at_least(1, "an integer")
PORT = between(1, 65535, "an integer")
MAV_ID = between(1, 255, "an integer")

Positive = Annotated[float, POSITIVE]
PathText = Annotated[str, PATH]


@dataclass(frozen=True)
class VesselConfig:
    name: Annotated[str, NAME]


@dataclass(frozen=True)
class ZenohConfig:
    mode: Annotated[str, one_of("peer", "client", "router")]
    listen: Annotated[tuple[str, ...], ENDPOINTS]
    connect: Annotated[tuple[str, ...], ENDPOINTS]
    multicast_scouting: bool
    shared_memory: bool  # zenoh's shared-memory transport to subscribers on this machine
    prefix: Annotated[str, PREFIX]  # "" = usv/<vessel>/perception (filled in at load)


@dataclass(frozen=True)
class SimOptions:
    """The synthetic world, live (camera and radar from one source)."""

    seed: Annotated[int, at_least(0, "an integer")]
    conditions: tuple[str, ...]  # names of edge_runtime.synth.conditions; [] = the natural mix
    camera_hz: Annotated[float, up_to(240)]
    radar_hz: Annotated[float, up_to(100)]
    scene: Annotated[int, at_least(0, "an integer")]
    scene_s: Positive  # one scene lasts this long, then the next scene starts
    max_objects: Annotated[int, between(0, 251, "an integer")]


@dataclass(frozen=True)
class ReplayOptions:
    """A WaterScenes-layout folder played back, camera and radar together."""

    path: PathText
    rate_hz: Annotated[float, at_least(0)]  # 0 = at the recorded timestamps (scaled by speed)
    speed: Positive
    loop: bool
    max_gap_s: Positive  # longer pauses in the recording are shortened to this


@dataclass(frozen=True)
class McapOptions:
    """A usv-edge MCAP recording played back, camera and radar together (``usv-edge record``)."""

    path: PathText  # one .mcap file or a folder of them (played in name order)
    rate_hz: Annotated[float, at_least(0)]  # 0 = at the recorded capture times (scaled by speed)
    speed: Positive
    loop: bool


@dataclass(frozen=True)
class OpenCVOptions:
    source: str  # V4L2 index ("0") or device path, video file, RTSP/HTTP URL, or a GStreamer pipeline
    backend: Annotated[str, one_of("auto", "v4l2", "gstreamer", "ffmpeg")]
    fps: Annotated[float, at_least(0)]  # 0 = what the device gives
    buffer_size: Annotated[int, COUNT]
    loop: bool  # a video file starts again at its end


@dataclass(frozen=True)
class CameraConfig:
    driver: Annotated[str, one_of("sim", "replay", "mcap", "opencv", "none")]
    width: Annotated[int, between(16, 8192, "an integer")]  # frames are delivered at this size
    height: Annotated[int, between(16, 8192, "an integer")]
    hfov_deg: Annotated[float, between(1, 179)]
    height_m: Positive  # above the water
    pitch_deg: Annotated[float, between(-45, 45)]  # positive = looking down
    calib: PathText  # "" = from the driver (sim rig, replay calib files); else a WaterScenes calib txt
    sim: SimOptions
    replay: ReplayOptions
    mcap: McapOptions
    opencv: OpenCVOptions


@dataclass(frozen=True)
class RadarCsvOptions:
    path: PathText  # a WaterScenes root (its radar/ is used) or the folder of CSVs itself
    speed: Positive
    loop: bool
    max_gap_s: Positive  # longer pauses in the recording are shortened to this


@dataclass(frozen=True)
class TiMmwaveOptions:
    """The out-of-box demo's data UART; the sensor must already be configured (sensorStart)."""

    port: str  # device path, or a pyserial URL such as socket://host:port
    baud: Annotated[int, COUNT]
    silence_timeout_s: Positive  # no valid frame for this long = radar lost (reopened)


@dataclass(frozen=True)
class Ars548Options:
    address: str  # multicast group of the detection lists, or a unicast address to bind
    port: Annotated[int, PORT]
    interface: str  # the NIC facing the radar: a name (eth1) or its address; "" = the one on sensor_address's subnet
    sensor_address: str  # the radar's own IPv4 address (factory 10.13.1.113), to find that interface by
    silence_timeout_s: Positive


@dataclass(frozen=True)
class RadarConfig:
    driver: Annotated[str, one_of("sim", "replay", "mcap", "radar_csv", "ti_mmwave", "ars548", "none")]
    max_points: Annotated[int, between(1, 100_000, "an integer")]  # per frame; more are dropped and counted
    radar_csv: RadarCsvOptions
    ti_mmwave: TiMmwaveOptions
    ars548: Ars548Options


@dataclass(frozen=True)
class PerceptionConfig:
    model: PathText  # "" = the bundled model
    # auto = INT8 (NAME.int8.onnx beside the model) only on a CPU where it is faster (edge_runtime.precision)
    precision: Annotated[str, one_of("auto", "fp32", "int8")]
    providers: tuple[str, ...]
    threads: Annotated[int, between(1, 64, "an integer")]
    radar_window_s: Annotated[float, up_to(10)]
    conf_threshold: Annotated[float, between(0, 1)]
    iou_threshold: Annotated[float, between(0, 1)]
    # What the model must be; a model whose metadata differs is refused. Empty / 0 = take the model's.
    classes: tuple[str, ...]
    radar_frames: Annotated[int, one_of_ints(0, 1, 3, 5)]
    input_width: Annotated[int, at_least(0, "an integer")]
    input_height: Annotated[int, at_least(0, "an integer")]


@dataclass(frozen=True)
class GridConfig:
    cell_m: Positive
    ahead_m: Positive
    side_m: Positive


@dataclass(frozen=True)
class OutputsConfig:
    preview_hz: Annotated[float, between(0, 30)]  # 0 = no preview
    preview_width: Annotated[int, between(16, 4096, "an integer")]
    status_hz: Annotated[float, up_to(50)]


@dataclass(frozen=True)
class MavlinkConfig:
    enabled: bool
    url: str
    source_system: Annotated[int, MAV_ID]
    source_component: Annotated[int, MAV_ID]
    autopilot_system: Annotated[int, MAV_ID]  # the autopilot is accepted only by these ids (its MAV_SYSID ...
    autopilot_component: Annotated[int, MAV_ID]  # ... and component, 1 on ArduPilot and PX4)
    rate_hz: Annotated[float, up_to(50)]
    hfov_deg: Annotated[float, between(0, 360)]  # 0 = the camera's hfov_deg
    yaw_deg: Annotated[float, between(-360, 360)]
    sectors: Annotated[int, between(1, 72, "an integer")]
    min_distance_m: Annotated[float, at_least(0)]  # blind zone: nearer cells are neither obstacle nor unknown
    max_distance_m: Positive
    stale_ms: Annotated[int, between(1, 5000, "an integer")]
    signing_key_file: PathText
    obstacle_3d: bool
    sim_autopilot: bool  # a simulated autopilot on the loopback (the embedded default's demo); never on a vessel


@dataclass(frozen=True)
class DashboardConfig:
    """The Foxglove WebSocket server and the crew web page (one optional process, only subscribing)."""

    enabled: bool
    foxglove_host: str  # address the Foxglove WebSocket server binds
    foxglove_port: Annotated[int, between(0, 65535, "an integer")]  # 0 = no Foxglove server
    tls_cert: PathText  # PEM certificate and PKCS#8 key: both set = wss:// only; "" = plain ws://
    tls_key: PathText
    web_host: str  # address the crew page binds
    web_port: Annotated[int, between(0, 65535, "an integer")]  # 0 = no crew page


@dataclass(frozen=True)
class RecorderConfig:
    """The MCAP voyage recorder (one optional process, only subscribing and reading the rings)."""

    enabled: bool
    out: PathText  # the folder of the recording's files
    camera_hz: Annotated[float, between(0, 30)]  # raw camera frames recorded per second as JPEG; 0 = none
    jpeg_quality: Annotated[int, between(10, 100, "an integer")]
    radar: bool  # full radar point sets
    file_mb: Annotated[float, at_least(1)]  # a file is closed and the next begun at this size ...
    file_s: Annotated[float, at_least(1)]  # ... or after this long
    budget_mb: Annotated[float, at_least(1)]  # all files together; the oldest is removed first
    min_free_mb: Annotated[float, at_least(0)]  # less free on the disk: stop writing (degraded), never crash
    flush_s: Annotated[float, between(0.1, 60)]  # a chunk ends at least this often: what a kill can lose


@dataclass(frozen=True)
class SupervisorConfig:
    restart_backoff_s: Annotated[float, up_to(60)]
    max_backoff_s: Annotated[float, up_to(600)]
    heartbeat_timeout_s: Annotated[float, up_to(60)]
    startup_timeout_s: Annotated[float, up_to(600)]  # silence allowed while a process says "starting" (model loading, compiling)


@dataclass(frozen=True)
class RuntimeConfig:
    vessel: VesselConfig
    zenoh: ZenohConfig
    camera: CameraConfig
    radar: RadarConfig
    perception: PerceptionConfig
    grid: GridConfig
    outputs: OutputsConfig
    mavlink: MavlinkConfig
    dashboard: DashboardConfig
    recorder: RecorderConfig
    supervisor: SupervisorConfig
    origin: str = DEFAULT_ORIGIN  # the file it came from, for messages; not a TOML key

    def model_path(self) -> Path:
        """The ONNX model to run: ``[perception] model``, or the bundled one when that is empty."""
        return Path(self.perception.model) if self.perception.model else BUNDLED_MODEL


# --- loading --------------------------------------------------------------------------------


def load_config(path: Path | str | None = None) -> RuntimeConfig:
    """The configuration of ``path`` laid over the embedded default; None = the default alone."""
    if path is None:
        return config_from_toml("", DEFAULT_ORIGIN)
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file") from None
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path}: cannot read: {error}") from None
    return config_from_toml(text, str(path), base_dir=path.resolve().parent)


def config_from_toml(text: str, origin: str = "<string>", base_dir: Path | None = None) -> RuntimeConfig:
    """Parse TOML text (as a file at ``origin`` would be) over the embedded default."""
    defaults = _parse(DEFAULT_CONFIG.read_text(encoding="utf-8"), DEFAULT_ORIGIN)
    values = _parse(text, origin)
    builder = _Builder(origin, base_dir)
    merged = builder.merge(defaults, values, RuntimeConfig, "")
    _sim_autopilot_stays_with_its_link(merged)
    config = builder.build(RuntimeConfig, merged, "")
    config = dataclasses.replace(config, origin=origin)
    _check_combinations(config, origin)
    if not config.zenoh.prefix:
        config = dataclasses.replace(
            config, zenoh=dataclasses.replace(config.zenoh, prefix=f"usv/{config.vessel.name}/perception"))
    return config


def _sim_autopilot_stays_with_its_link(merged: dict[str, Any]) -> None:
    """The embedded default's simulated autopilot belongs to the embedded default's link: a file
    that sets ``mavlink.url`` (a real autopilot, SITL) gets none unless it says
    ``sim_autopilot = true`` itself (values a file set are ``(value, True)`` pairs here)."""
    mavlink = merged["mavlink"]
    if isinstance(mavlink.get("url"), tuple) and not isinstance(mavlink.get("sim_autopilot"), tuple):
        mavlink["sim_autopilot"] = False


def build_typed(cls: type, tables: dict[str, Any], origin: str) -> Any:
    """TOML tables as the frozen dataclass ``cls``, with every check and message of this loader
    (dotted field paths, did-you-mean); a key the tables leave out takes the dataclass's own
    default. The training configs load through this, so both packages share one engine."""
    if not isinstance(tables, dict):
        raise ConfigError(f"{origin}: expected a table, got {_describe(tables)}")
    builder = _Builder(origin, None)
    return builder.build(cls, builder.merge(defaults_of(cls), tables, cls, ""), "")


def as_tables(record: Any) -> dict[str, Any]:
    """A dataclass as nested TOML tables (tuples as lists, enums as values): what ``build_typed`` reads."""
    return _as_toml(dataclasses.asdict(record))


def defaults_of(cls: type) -> dict[str, Any]:
    """The dataclass's field defaults as nested tables (nested records as their own defaults)."""
    hints = typing.get_type_hints(cls, include_extras=True)
    tables: dict[str, Any] = {}
    for item in dataclasses.fields(cls):
        kind = _strip(hints[item.name])
        if item.default is not dataclasses.MISSING:
            default = item.default
        elif item.default_factory is not dataclasses.MISSING:
            default = item.default_factory()
        else:
            continue
        tables[item.name] = defaults_of(kind) if dataclasses.is_dataclass(kind) else _as_toml(default)
    return tables


def _as_toml(value: Any) -> Any:
    """A Python default as TOML would hold it: tuples as lists, enums as their values."""
    if isinstance(value, (tuple, list)):
        return [_as_toml(v) for v in value]
    if isinstance(value, dict):
        return {k: _as_toml(v) for k, v in value.items()}
    return value.value if isinstance(value, enum.Enum) else value


def _parse(text: str, origin: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{origin}: not valid TOML: {error}") from None


def _describe(value: Any) -> str:
    if isinstance(value, dict):
        return "a table"
    try:
        return json.dumps(value)
    except TypeError:
        return repr(value)


TYPE_WORDS = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


class _Builder:
    """Walks the dataclasses with the TOML tables, checking as it goes."""

    def __init__(self, origin: str, base_dir: Path | None) -> None:
        self.origin = origin
        self.base_dir = base_dir

    def error(self, dotted: str, message: str) -> ConfigError:
        return ConfigError(f"{self.origin}: {dotted}: {message}")

    def merge(self, defaults: dict, values: dict, cls: type, prefix: str) -> dict:
        """``values`` over ``defaults``; a key the dataclass does not know is an error."""
        hints = typing.get_type_hints(cls, include_extras=True)
        known = [f.name for f in dataclasses.fields(cls) if f.name != "origin"]
        merged = dict(defaults)
        for key, value in values.items():
            dotted = f"{prefix}{key}"
            if key not in known:
                close = difflib.get_close_matches(key, known, n=1)
                hint = f'did you mean "{close[0]}"? ' if close else ""
                where = f"[{prefix[:-1]}]" if prefix else "the top level"
                raise self.error(dotted, f"unknown key; {hint}valid keys of {where}: {', '.join(known)}")
            kind = _strip(hints[key])
            if dataclasses.is_dataclass(kind):
                if not isinstance(value, dict):
                    raise self.error(dotted, f"expected a table ([{dotted}]), got {_describe(value)}")
                merged[key] = self.merge(defaults.get(key, {}), value, kind, dotted + ".")
            else:
                merged[key] = (value, True)  # (value, from this file): only the file's paths are relative to it
        return merged

    def build(self, cls: type, table: dict, prefix: str) -> Any:
        hints = typing.get_type_hints(cls, include_extras=True)
        values = {}
        for item in dataclasses.fields(cls):
            if item.name == "origin":
                continue
            dotted = f"{prefix}{item.name}"
            if item.name not in table:
                raise ConfigError(f"{DEFAULT_ORIGIN}: {dotted}: missing (the embedded default must state every key)")
            raw = table[item.name]
            kind = _strip(hints[item.name])
            if dataclasses.is_dataclass(kind):
                values[item.name] = self.build(kind, raw, dotted + ".")
            else:
                value, from_file = raw if isinstance(raw, tuple) else (raw, False)
                values[item.name] = self.value(hints[item.name], value, dotted, from_file)
        try:
            return cls(**values)
        except (TypeError, ValueError) as error:  # the record's own checks (its __post_init__)
            where = f"{prefix[:-1]}: " if prefix else ""
            raise ConfigError(f"{self.origin}: {where}{error}") from None

    def value(self, hint: Any, value: Any, dotted: str, from_file: bool) -> Any:
        check = next((m for m in getattr(hint, "__metadata__", ()) if isinstance(m, Check)), None)
        kind = _strip(hint)
        expect = check.expect if check else _type_word(kind)
        converted = _convert(kind, value)
        if converted is None:
            raise self.error(dotted, f"expected {expect}, got {_describe(value)}")
        if isinstance(converted, float) and not math.isfinite(converted):  # nan passes every comparison
            raise self.error(dotted, f"expected {expect} (finite: inf and nan are not allowed), got {value}")
        if check is not None and not check.valid(converted):
            raise self.error(dotted, f"expected {expect}, got {_describe(value)}")
        if check is PATH and converted and from_file and self.base_dir is not None:
            converted = str(self.base_dir / Path(converted).expanduser())
        return converted


def _strip(hint: Any) -> Any:
    return typing.get_args(hint)[0] if typing.get_origin(hint) is Annotated else hint


def _type_word(kind: Any) -> str:
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        return f"a list of {_type_word(args[0]).removeprefix('a ').removeprefix('an ')}s"
    if origin is tuple:
        return f"a list of {len(args)} values ({', '.join(_type_word(a) for a in args)})"
    if origin is dict:
        return f"a table of {_type_word(args[1]).removeprefix('a ').removeprefix('an ')}s"
    if isinstance(kind, type) and issubclass(kind, enum.Enum):
        return "one of " + ", ".join(f'"{member.value}"' for member in kind)
    return "any value" if kind is Any else TYPE_WORDS[kind]


def _convert(kind: Any, value: Any) -> Any:
    """The value as ``kind``, or None when it is not one (TOML integers are fine as floats)."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            return None
        kinds = [args[0]] * len(value) if len(args) == 2 and args[1] is Ellipsis else list(args)
        if len(kinds) != len(value):
            return None
        items = [_convert(k, v) for k, v in zip(kinds, value)]
        return None if any(item is None for item in items) else tuple(items)
    if origin is dict:
        if not isinstance(value, dict):
            return None
        items = {str(k): _convert(args[1], v) for k, v in value.items()}
        return None if any(item is None for item in items.values()) else items
    if kind is Any:
        return value
    if isinstance(kind, type) and issubclass(kind, enum.Enum):
        return kind(value) if value in {member.value for member in kind} else None
    if kind is bool:
        return value if isinstance(value, bool) else None
    if kind is int:
        return value if isinstance(value, int) and not isinstance(value, bool) else None
    if kind is float:
        return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None
    if kind is str:
        return value if isinstance(value, str) else None
    raise TypeError(f"no TOML conversion for {kind}")  # a field type this module does not handle


def loopback_udp(url: str) -> bool:
    """A ``[mavlink] url`` of UDP on this computer only (127.0.0.0/8 or localhost)."""
    scheme, _, address = url.strip().partition(":")
    host = address.rpartition(":")[0]
    if scheme not in ("udpout", "udpin") or not host:
        return False
    try:
        return host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _check_combinations(config: RuntimeConfig, origin: str) -> None:
    """Rules that span fields: each error names the field to change."""
    camera, radar = config.camera.driver, config.radar.driver

    def fail(dotted: str, message: str) -> None:
        raise ConfigError(f"{origin}: {dotted}: {message}")

    if camera in COMBINED_DRIVERS and radar not in (camera, "none"):
        fail("radar.driver", f'camera.driver = "{camera}" delivers radar too; set radar.driver = "{camera}" '
             f'(or "none" for camera only), got "{radar}"')
    if radar in COMBINED_DRIVERS and camera != radar:
        fail("radar.driver", f'"{radar}" radar comes with the {radar} camera; set camera.driver = "{radar}" too, '
             f'got "{camera}"')
    if camera == "replay" and not config.camera.replay.path:
        fail("camera.replay.path", 'required by camera.driver = "replay": the WaterScenes folder to play')
    if camera == "mcap" and not config.camera.mcap.path:
        fail("camera.mcap.path", 'required by camera.driver = "mcap": the .mcap file or folder to play')
    if bool(config.dashboard.tls_cert) != bool(config.dashboard.tls_key):
        fail("dashboard.tls_key", "tls_cert and tls_key go together: set both (wss://) or neither (ws://)")
    if radar == "radar_csv" and not config.radar.radar_csv.path:
        fail("radar.radar_csv.path", 'required by radar.driver = "radar_csv": the folder holding radar/*.csv')
    if camera == "sim" and config.camera.sim.conditions:
        from edge_runtime.synth.conditions import parse_condition_names

        try:
            parse_condition_names(config.camera.sim.conditions)
        except ValueError as error:
            fail("camera.sim.conditions", str(error))
    if config.mavlink.sim_autopilot and not loopback_udp(config.mavlink.url):
        fail("mavlink.sim_autopilot", f"true plays the autopilot on this computer and needs a loopback UDP "
             f'mavlink.url ("udpout:127.0.0.1:PORT" or "udpin:127.0.0.1:PORT"), got "{config.mavlink.url}"; '
             "set sim_autopilot = false to talk to a real autopilot")
    supervisor = config.supervisor
    if supervisor.max_backoff_s < supervisor.restart_backoff_s:
        fail("supervisor.max_backoff_s", f"must be >= supervisor.restart_backoff_s ({supervisor.restart_backoff_s:g})"
             f", got {supervisor.max_backoff_s:g}")


def as_dict(config: RuntimeConfig) -> dict[str, Any]:
    """Plain dict of the configuration (for the config queryable and the logs)."""
    return dataclasses.asdict(config)


"""Process replay, as openpilot does it, for three processes: perception (this module), the MAVLink
bridge's obstacle feed (mavlink_feed_replay.py) and the zenoh publisher's detections and grid
(publisher_replay.py); the inputs of the last two are the perception references below.

Perception: the inputs perception read from its streams during a short run of the embedded default
configuration (the sim world, the bundled model) are kept in tests/data/replay/perception/; the
process logic (``Pipeline.camera_frame``, what the perception loop calls per camera frame) runs
alone on them, and what it produced is compared with the stored reference outputs under the
tolerances below. A change that alters the outputs fails the test until the references are
regenerated on purpose: ``python tests/replay/update_refs.py`` (which
then redoes the feed's and the publisher's references on the new ones).

Inputs (``inputs.npz``): per camera frame, the camera record exactly as it was in the ring and the
radar records perception read beside it (``recent(radar_frames + 4)``), as raw ring payloads with
their stamps. References (``refs.json`` + ``refs_grid.npz``): each frame's DetectionsMsg without
the ignored fields, and its grid cells.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from edge_runtime.config import RuntimeConfig, config_from_toml
from edge_runtime.inference import OnnxModel
from edge_runtime.interfaces.messages import DetectionsMsg, GridMsg, decode_detections, encode_perception
from edge_runtime.interfaces.records import decode_camera, decode_radar
from edge_runtime.perception.grid import GridSpec
from edge_runtime.perception.process import Pipeline

DATA = Path(__file__).resolve().parents[1] / "data" / "replay" / "perception"
INPUTS, REFS, REFS_GRID = DATA / "inputs.npz", DATA / "refs.json", DATA / "refs_grid.npz"
UPDATE = "python tests/replay/update_refs.py"

IGNORED = ("latency_ms",)  # wall-clock time of each stage: differs on every run
TOLERANCES = {  # per detection field: what another CPU's floating-point order may move
    "score": 2e-3,
    "box_xyxy": 1.0,  # pixels
    "range_m": 0.1,
    "bearing_deg": 0.2,
    "radial_velocity_mps": 1e-6,  # taken from a radar point, not computed
    "elevation_deg": 0.2,
    "position_body_m": 0.1,
}
GRID_CELLS_DIFFERING = 0.002  # share of grid cells that may differ (cells at a segmentation edge)


@dataclass
class Inputs:
    """What perception read: per camera frame, its record and the radar records beside it."""

    camera: list[tuple[tuple[int, int, int], bytes]]  # (seq, mono_ns, wall_ns), payload
    radar: list[list[tuple[tuple[int, int, int], bytes]]]  # per camera frame, oldest first


def replay_config() -> RuntimeConfig:
    """The embedded default, with one inference thread and the FP32 model (the same operators in the
    same order on every machine; ``precision = "auto"`` would take INT8 on some CPUs)."""
    return config_from_toml('[perception]\nthreads = 1\nprecision = "fp32"\n', "replay")


def save_inputs(inputs: Inputs, path: Path = INPUTS) -> None:
    """One array per record; a radar record read beside several camera frames is stored once."""
    arrays: dict[str, np.ndarray] = {}
    for i, (stamp, payload) in enumerate(inputs.camera):
        arrays[f"camera_{i}_stamp"] = np.array(stamp, np.int64)
        arrays[f"camera_{i}"] = np.frombuffer(payload, np.uint8)
        arrays[f"camera_{i}_radar"] = np.array([radar_stamp[0] for radar_stamp, _ in inputs.radar[i]], np.int64)
        for radar_stamp, radar_payload in inputs.radar[i]:
            arrays[f"radar_{radar_stamp[0]}_stamp"] = np.array(radar_stamp, np.int64)
            arrays[f"radar_{radar_stamp[0]}"] = np.frombuffer(radar_payload, np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)


def load_inputs(path: Path = INPUTS) -> Inputs:
    with np.load(path) as data:
        frames = sorted({int(k.split("_")[1]) for k in data.files if k.startswith("camera_")})
        camera, radar = [], []
        for i in frames:
            camera.append((tuple(int(v) for v in data[f"camera_{i}_stamp"]), data[f"camera_{i}"].tobytes()))
            radar.append([(tuple(int(v) for v in data[f"radar_{seq}_stamp"]), data[f"radar_{seq}"].tobytes())
                          for seq in data[f"camera_{i}_radar"]])
    return Inputs(camera, radar)


def run_perception(inputs: Inputs, config: RuntimeConfig | None = None) -> list[tuple[DetectionsMsg, GridMsg]]:
    """The perception logic alone on the recorded inputs, one output per camera frame."""
    config = config or replay_config()
    model = OnnxModel(config.model_path(), providers=config.perception.providers,
                      intra_op_threads=config.perception.threads)
    pipeline = Pipeline(model, config)
    outputs = []
    for seq, ((_, camera), radar) in enumerate(zip(inputs.camera, inputs.radar)):
        frames = [decode_radar(payload) for _, payload in radar]
        outputs.append(pipeline.camera_frame(decode_camera(camera), frames, seq))
    return outputs


def reference_of(message: DetectionsMsg) -> dict:
    """The message as stored: every field but the ignored ones."""
    return {key: value for key, value in asdict(message).items() if key not in IGNORED}


def save_refs(outputs: list[tuple[DetectionsMsg, GridMsg]]) -> None:
    REFS.write_text(json.dumps({"ignored": list(IGNORED), "frames": [reference_of(m) for m, _ in outputs]},
                               indent=1) + "\n")
    np.savez_compressed(REFS_GRID, **{f"grid_{i}": grid.cells for i, (_, grid) in enumerate(outputs)})


def published_payloads(config: RuntimeConfig | None = None) -> list[bytes]:
    """The perception ring records of the reference outputs: what perception published for each frame
    (the grid's extent is the configuration's, ``latency_ms`` the ignored field left empty). They are
    the recorded inputs of the processes that read perception (mavlink_feed_replay.py,
    publisher_replay.py)."""
    config = config or replay_config()
    spec = GridSpec(config.grid.cell_m, config.grid.ahead_m, config.grid.side_m)
    frames = json.loads(REFS.read_text())["frames"]
    payloads = []
    with np.load(REFS_GRID) as grids:
        for i, fields in enumerate(frames):
            message = decode_detections(json.dumps({**fields, "latency_ms": {}}))
            payloads.append(encode_perception(message, spec.message(message.seq, message.stamp, grids[f"grid_{i}"])))
    return payloads


def differences(outputs: list[tuple[DetectionsMsg, GridMsg]]) -> list[str]:
    """Every way the outputs differ from the references beyond the tolerances, one line each."""
    frames = json.loads(REFS.read_text())["frames"]
    problems = [] if len(frames) == len(outputs) else [f"{len(outputs)} outputs, references have {len(frames)}"]
    with np.load(REFS_GRID) as grids:
        for i, ((message, grid), expected) in enumerate(zip(outputs, frames)):
            got = json.loads(json.dumps(reference_of(message)))  # tuples as lists, as stored
            problems += compare(f"frame {i}", got, expected, TOLERANCES)
            cells = grids[f"grid_{i}"]
            if cells.shape != grid.cells.shape:
                problems.append(f"frame {i}: grid {grid.cells.shape}, reference {cells.shape}")
            elif (share := float(np.mean(cells != grid.cells))) > GRID_CELLS_DIFFERING:
                problems.append(f"frame {i}: {share:.2%} of the grid cells differ (at most "
                                f"{GRID_CELLS_DIFFERING:.2%} may)")
    return problems


def compare(where: str, got: object, expected: object, tolerances: dict[str, float], field: str = "") -> list[str]:
    """Every difference between ``got`` and ``expected`` (JSON-shaped), one line each naming where;
    numbers of a field in ``tolerances`` may differ by that much, everything else must be equal."""
    if isinstance(expected, dict) and isinstance(got, dict):
        if got.keys() != expected.keys():
            return [f"{where}: fields {sorted(got)} != reference {sorted(expected)}"]
        return [p for key in expected for p in compare(f"{where}.{key}", got[key], expected[key], tolerances, key)]
    if isinstance(expected, list) and isinstance(got, list):
        if len(got) != len(expected):
            return [f"{where}: {len(got)} items, reference {len(expected)}: {got} != {expected}"]
        return [p for k, (a, b) in enumerate(zip(got, expected))
                for p in compare(f"{where}[{k}]", a, b, tolerances, field)]
    tolerance = tolerances.get(field)
    if tolerance is not None and isinstance(got, float | int) and isinstance(expected, float | int):
        return [] if abs(got - expected) <= tolerance else [f"{where}: {got} != {expected} (tolerance {tolerance})"]
    return [] if got == expected else [f"{where}: {got!r} != reference {expected!r}"]

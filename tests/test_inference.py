"""edge_runtime.inference and model_metadata: providers from configuration with CPU fallback, session
options, the I/O contract, input checks, and strict metadata parsing."""

from __future__ import annotations

import dataclasses
import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import helper

from edge_runtime.inference import (
    CPU,
    ModelInputError,
    ModelLoadError,
    OnnxModel,
    canonical_provider,
    create_session,
    prepare_inputs,
)
from edge_runtime.model_metadata import KEY_PREFIX, MetadataError, ModelMetadata
from edge_runtime.preprocess.revp import RevpConfig
from edge_runtime.synth.world import SynthConfig, SyntheticWorld
from edge_runtime.waterscenes.schema import DETECTION_CLASSES, SEMANTIC_CLASSES
from helpers import openvino_device_types, require_openvino_cpu

MODEL = "asy-vrnet-nano"


def metadata(**changes: object) -> ModelMetadata:
    base = ModelMetadata(
        model_name=MODEL, model_version="1.2", precision="fp32", detection_classes=DETECTION_CLASSES,
        segmentation_classes=SEMANTIC_CLASSES, drivable_class="water", input_size=(64, 32), letterbox_pad_value=114,
        radar_frames=3, revp=RevpConfig(splat_radius=2), metrics={"map50_95": 0.4, "drivable_miou": None},
        source={"checkpoint": "best.pt", "config": {"model": {"name": MODEL}}},
    )
    return dataclasses.replace(base, **changes)


def test_missing_provider_falls_back_to_cpu_with_one_log_line(exported: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="edge_runtime.inference"):
        session, meta = create_session(exported, providers=["CUDAExecutionProvider"])
    assert session.get_providers() == [CPU]
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "CUDAExecutionProvider" in warnings[0].getMessage()
    assert "CPUExecutionProvider" in warnings[0].getMessage()
    assert meta.model_name == MODEL


def test_unknown_provider_is_a_clear_error(exported: Path) -> None:
    with pytest.raises(ValueError, match="unknown execution provider 'WarpDriveExecutionProvider'.*CUDAExecutionProvider"):
        create_session(exported, providers=["WarpDriveExecutionProvider"])



def test_openvino_plugin_runs_the_model_as_the_cpu_does(exported: Path, caplog: pytest.LogCaptureFixture) -> None:
    require_openvino_cpu()
    with caplog.at_level(logging.WARNING, logger="edge_runtime.inference"):
        openvino = OnnxModel(exported, providers=["openvino"])
    assert not caplog.records, [r.getMessage() for r in caplog.records]
    assert openvino.providers == ["OpenVINOExecutionProvider", CPU]
    cpu = OnnxModel(exported)
    sample = SyntheticWorld(SynthConfig(width=160, height=90, seed=3)).frame(0)
    image, revp = prepare_inputs(sample, cpu.metadata)
    expected, got = cpu.run(image, revp), openvino.run(image, revp)
    # f32 agreement: OpenVINO is pinned to f32 (bf16, its default on CPUs with AMX, moves boxes by ~1e-2 px)
    assert np.abs(got.boxes - expected.boxes).max() < 1e-3
    assert np.abs(got.obj - expected.obj).max() < 1e-5 and np.abs(got.cls - expected.cls).max() < 1e-5
    assert (got.seg_map == expected.seg_map).mean() >= 0.999


def test_plugin_provider_without_its_device_or_package_falls_back_to_cpu(
    exported: Path, caplog: pytest.LogCaptureFixture, tmp_path: Path
) -> None:
    present = openvino_device_types()
    absent = next(kind for kind in ("NPU", "GPU", "FPGA") if kind not in present)
    with caplog.at_level(logging.WARNING, logger="edge_runtime.inference"):
        session, _ = create_session(exported, providers=[("openvino", {"device_type": absent.lower()})])
    assert session.get_providers() == [CPU]
    assert len(caplog.records) == 1
    if present:  # the plugin runs here, but not on that device
        assert f"no {absent} device" in caplog.records[0].getMessage()
    else:  # installed, but it offers nothing on this machine (an AMD CPU): the warning says so
        message = caplog.records[0].getMessage()
        assert "OpenVINOExecutionProvider not available" in message and "installed but found no device" in message
    # A process where the plugin's package cannot be imported: CPU, and the warning says what to install.
    script = (
        "import sys, logging; sys.modules['onnxruntime_ep_openvino'] = None; logging.basicConfig()\n"
        "from edge_runtime.inference import create_session\n"
        f"session, _ = create_session({str(exported)!r}, providers=['openvino'])\n"
        "print(session.get_providers())"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == str([CPU])
    assert "OpenVINOExecutionProvider not available" in result.stderr and "onnxruntime-ep-openvino" in result.stderr

def test_short_provider_names_and_session_options(exported: Path, caplog: pytest.LogCaptureFixture) -> None:
    assert canonical_provider("tensorrt") == "TensorrtExecutionProvider"
    assert canonical_provider("OpenVINO") == "OpenVINOExecutionProvider"
    with caplog.at_level(logging.WARNING, logger="edge_runtime.inference"):
        session, _ = create_session(exported, providers=["cpu"], intra_op_threads=1)
    assert not caplog.records
    options = session.get_session_options()
    assert options.intra_op_num_threads == 1
    assert options.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    spinning, _ = create_session(exported, spinning=True)
    assert spinning.get_session_options().get_session_config_entry("session.intra_op.allow_spinning") == "1"
    with pytest.raises(ValueError, match="intra_op_threads"):
        create_session(exported, intra_op_threads=0)


def test_run_returns_the_contract_and_checks_its_inputs(exported: Path) -> None:
    model = OnnxModel(exported)
    sample = SyntheticWorld(SynthConfig(width=160, height=90, seed=2)).frame(0)
    image, revp = prepare_inputs(sample, model.metadata)
    assert image.shape == (64, 64, 3) and revp.shape == (4, 64, 64)
    out = model.run(image, revp)
    anchors = 8 * 8 + 4 * 4 + 2 * 2
    assert out.boxes.shape == (anchors, 4) and out.obj.shape == (anchors,) and out.cls.shape == (anchors, 7)
    assert 0 <= out.obj.min() and out.obj.max() <= 1 and out.seg_map.max() < len(SEMANTIC_CLASSES)
    with pytest.raises(ModelInputError, match=r"image: expected .* uint8 \(64, 64, 3\), got float32"):
        model.run(image.astype(np.float32), revp)
    with pytest.raises(ModelInputError, match=r"revp: expected .* \(4, 64, 64\), got float32 \(4, 32, 64\)"):
        model.run(image, revp[:, :32])
    with pytest.raises(ModelInputError, match="accumulated over 3 frames"):
        prepare_inputs(dataclasses.replace(sample, radar_accumulated={}), dataclasses.replace(model.metadata, radar_frames=3))


def test_a_graph_off_the_contract_is_refused(tmp_path: Path) -> None:
    """Valid metadata on a graph whose image input is float: ModelLoadError naming the input."""
    value = helper.make_tensor_value_info
    graph = helper.make_graph(
        [helper.make_node("Identity", ["image"], ["boxes"])], "g",
        [value("image", onnx.TensorProto.FLOAT, [1, 32, 64, 3]), value("radar", onnx.TensorProto.FLOAT, [1, 4, 32, 64])],
        [value("boxes", onnx.TensorProto.FLOAT, [1, 32, 64, 3])],
    )
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    for key, text in metadata().to_props().items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, text
    path = tmp_path / "off-contract.onnx"
    onnx.save(proto, str(path))
    assert ModelMetadata.from_file(path) == metadata()
    with pytest.raises(ModelLoadError, match=r"input 'image' should be tensor\(uint8\) \[1, 32, 64, 3\]"):
        create_session(path)
    with pytest.raises(FileNotFoundError, match="export one"):
        create_session(tmp_path / "absent.onnx")


def test_metadata_props_round_trip_and_strict_parsing() -> None:
    int8 = metadata(precision="int8", quantization={"target": "arm64", "gate": {"passed": True}})
    props = int8.to_props()
    assert all(key.startswith(KEY_PREFIX) for key in props) and json.loads(props["usv_edge.input_size"]) == [64, 32]
    assert ModelMetadata.from_props({**props, "other.tool": "x"}, "m.onnx") == int8
    for key, bad, message in [
        ("usv_edge.model_name", None, "'usv_edge.model_name' is missing"),
        ("usv_edge.input_size", "[64]", "usv_edge.input_size: expected [width, height]"),
        ("usv_edge.precision", '"fp16"', "usv_edge.precision: expected one of"),
        ("usv_edge.metrics", '{"map50_95": "high"}', "usv_edge.metrics"),
        ("usv_edge.revp", '{"floor": 0.05}', "usv_edge.revp: REVP config dict: missing keys"),
        ("usv_edge.schema_version", "99", "schema_version is 99"),
        ("usv_edge.quantization", "null", "usv_edge.quantization: must be set exactly when precision is int8"),
    ]:
        changed = {k: v for k, v in props.items() if k != key}
        if bad is not None:
            changed[key] = bad
        with pytest.raises(MetadataError, match=message.replace("[", r"\[")) as caught:
            ModelMetadata.from_props(changed, "m.onnx")
        assert str(caught.value).startswith("m.onnx: ")
    with pytest.raises(MetadataError, match="drivable_class"):
        metadata(drivable_class="sky")

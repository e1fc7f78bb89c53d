"""`usv-train quantize` and the accuracy gate on a small random-weights nano model: the INT8 file is
QDQ with the target's types and its metadata, too few calibration frames are refused, and the gate
rejects a deliberately broken model with a non-zero exit."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper

from edge_runtime.model_metadata import ModelMetadata
from training import cli as train_cli
from training.export.quantize import (
    QuantizeError,
    calibration_indices,
    chunk_size,
    fine_convs,
    norm_only_gemms,
    tail_nodes,
)

MODEL = "asy-vrnet-nano"
SEG_BIAS = "network.segmentation_head.classify.bias"
WATER = 8  # index of "water" in SEMANTIC_CLASSES


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("quantize") / "synth"
    assert train_cli.main(["synth", "--out", str(root), "--frames", "24", "--seed", "4", "--size", "128x96",
                           "--split", "0.5,0.5,0"]) == 0
    return root


def with_water_bias(source: Path, target: Path, shift: float) -> Path:
    """A copy whose segmentation head favours (shift > 0) or never predicts (shift < 0) water."""
    proto = onnx.load(str(source))
    bias = next(init for init in proto.graph.initializer if init.name == SEG_BIAS)
    values = numpy_helper.to_array(bias).copy()
    values[WATER] += shift
    bias.CopyFrom(numpy_helper.from_array(values, SEG_BIAS))
    onnx.save(proto, str(target))
    return target


def test_quantize_writes_an_accepted_qdq_int8_model(exported: Path, dataset: Path, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "model.int8.onnx"
    status = train_cli.main(["quantize", "--model", str(exported), "--calib", str(dataset), "--out", str(out),
                             "--min-calib-frames", "8", "--no-progress"])
    printed = capsys.readouterr().out
    assert status == 0, printed
    assert "accuracy gate on split 'val'" in printed and "PASSED" in printed
    assert f"  candidate {out}\n" in printed and "rejected" not in printed and "ungated" not in printed
    graph = onnx.load(str(out)).graph
    ops = {node.op_type for node in graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    zero_points = {init.name: init.data_type for init in graph.initializer}
    activation_types = {zero_points[n.input[2]] for n in graph.node if n.op_type == "QuantizeLinear"}
    assert activation_types == {onnx.TensorProto.UINT8}  # x86 without VNNI: unsigned activations
    metadata = ModelMetadata.from_file(out)
    assert metadata.precision == "int8"
    quant = metadata.quantization
    assert quant["target"] == "x86" and quant["activation_type"] == "QUInt8" and quant["reduce_range"] is True
    assert quant["calibration"] == {"data": dataset.name, "split": "train", "frames": 12, "seed": 0}
    fp32 = set(quant["fp32_nodes"])
    offsets = [n.name for n in onnx.load(str(exported)).graph.node if n.op_type == "Conv" and n.name in fp32]
    assert quant["fp32_stride"] == 4 and offsets, "the full- and quarter-resolution convolutions stay FP32"
    assert quant["gate"]["passed"] is True and quant["gate"]["split"] == "val" and quant["gate"]["frames"] == 12
    assert metadata.metrics == quant["gate"]["candidate"]
    assert metadata.input_size == (64, 64) and metadata.model_name == MODEL
    assert not (tmp_path / "model.int8.rejected.onnx").exists()


def test_too_few_calibration_frames_are_refused_naming_the_option(exported: Path, dataset: Path,
                                                                  tmp_path: Path) -> None:
    out = tmp_path / "model.int8.onnx"
    result = subprocess.run([str(Path(sys.executable).parent / "usv-train"), "quantize", "--model", str(exported),
                             "--calib", str(dataset), "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 2, result.stderr
    error = result.stderr.strip()
    assert error.count("\n") == 0, error  # one line
    assert "has 12 frames; calibration needs at least 100" in error and "lower --min-calib-frames" in error
    assert not out.exists()


def test_calibrating_on_the_gate_split_is_refused(exported: Path, dataset: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    assert train_cli.main(["quantize", "--model", str(exported), "--calib", str(dataset), "--out",
                           str(tmp_path / "q.onnx"), "--calib-split", "val", "--min-calib-frames", "8"]) == 2
    assert "frames the calibration has not seen" in capsys.readouterr().err


def test_gate_rejects_a_broken_model(exported: Path, dataset: Path, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    """Reference sees water everywhere (drivable IoU = the water share of the labels); the broken copy
    never reports water: the gate must fail on drivable mIoU and exit 1."""
    good = with_water_bias(exported, tmp_path / "good.onnx", 100.0)
    broken = with_water_bias(exported, tmp_path / "broken.onnx", -100.0)
    status = train_cli.main(["gate", "--reference", str(good), "--candidate", str(broken), "--data", str(dataset),
                             "--no-progress"])
    printed = capsys.readouterr().out
    assert status == 1, printed
    drivable = next(line for line in printed.splitlines() if line.startswith("drivable mIoU"))
    assert drivable.endswith("FAIL") and "FAILED: drivable mIoU dropped" in printed
    assert train_cli.main(["gate", "--reference", str(good), "--candidate", str(good), "--data", str(dataset),
                           "--no-progress"]) == 0


def test_tail_nodes_are_what_follows_the_last_convolutions() -> None:
    """conv1 -> relu -> conv2 -> sigmoid -> out, and relu also feeds a reshape output: only the nodes
    after which no convolution follows stay FP32."""
    weight = numpy_helper.from_array(np.ones((1, 1, 1, 1), np.float32), "w")
    nodes = [
        helper.make_node("Conv", ["x", "w"], ["a"], name="conv1"),
        helper.make_node("Relu", ["a"], ["b"], name="relu"),
        helper.make_node("Conv", ["b", "w"], ["c"], name="conv2"),
        helper.make_node("Sigmoid", ["c"], ["y"], name="sigmoid"),
        helper.make_node("Identity", ["b"], ["z"], name="side"),
    ]
    value = helper.make_tensor_value_info
    graph = helper.make_graph(nodes, "g", [value("x", onnx.TensorProto.FLOAT, [1, 1, 4, 4])],
                              [value("y", onnx.TensorProto.FLOAT, None), value("z", onnx.TensorProto.FLOAT, None)],
                              [weight])
    assert sorted(tail_nodes(helper.make_model(graph))) == ["conv2", "side", "sigmoid"]


def test_fine_convs_are_those_at_the_given_stride_or_finer() -> None:
    """x 16x16 -> full (stride 1) -> quarter (stride 4) -> coarse (stride 8): which stay FP32; a 1-D
    convolution (ECA's) has no image resolution and is left to the quantiser."""
    value = helper.make_tensor_value_info
    weights = [numpy_helper.from_array(np.ones((1, 1, 1, 1), np.float32), "w")]
    nodes = [
        helper.make_node("Conv", ["x", "w"], ["a"], name="full"),
        helper.make_node("Conv", ["a", "w"], ["b"], name="quarter", strides=[4, 4]),
        helper.make_node("Relu", ["b"], ["c"], name="relu"),
        helper.make_node("Conv", ["c", "w"], ["y"], name="coarse", strides=[2, 2]),
    ]
    weights.append(numpy_helper.from_array(np.ones((1, 1, 3), np.float32), "w1d"))
    nodes.append(helper.make_node("Conv", ["v", "w1d"], ["u"], name="eca", pads=[1, 1]))
    graph = helper.make_graph(nodes, "g", [value("x", onnx.TensorProto.FLOAT, [1, 1, 16, 16]),
                                           value("v", onnx.TensorProto.FLOAT, [1, 1, 16])],
                              [value("y", onnx.TensorProto.FLOAT, None), value("u", onnx.TensorProto.FLOAT, None)],
                              weights)
    model = onnx.shape_inference.infer_shapes(helper.make_model(graph))
    assert fine_convs(model, 16, 4) == ["full", "quarter"]
    assert fine_convs(model, 16, 1) == ["full"] and fine_convs(model, 16, 8) == ["full", "quarter", "coarse"]
    assert fine_convs(model, 16, 0) == []
    with pytest.raises(QuantizeError, match="'full' has no inferred output shape"):
        fine_convs(helper.make_model(graph), 16, 4)


def test_gemms_feeding_only_norms_stay_fp32() -> None:
    """features -> reshape -> ReduceL2 is the clustering's norm path; a Gemm whose output also
    feeds anything else (here an Add) is left to the quantiser."""
    value = helper.make_tensor_value_info
    weights = [numpy_helper.from_array(np.ones((4, 8), np.float32), "w"),
               numpy_helper.from_array(np.array([2, 4, 2, 2], np.int64), "shape")]
    nodes = [
        helper.make_node("Gemm", ["x", "w"], ["f"], name="features"),
        helper.make_node("Reshape", ["f", "shape"], ["heads"], name="split_heads"),
        helper.make_node("ReduceL2", ["heads"], ["norms"], name="norms", axes=[-1], keepdims=0),
        helper.make_node("Gemm", ["x", "w"], ["g"], name="mixed"),
        helper.make_node("ReduceL2", ["g"], ["g_norm"], name="g_norm", axes=[-1], keepdims=0),
        helper.make_node("Add", ["g", "g"], ["y"], name="add"),
    ]
    graph = helper.make_graph(nodes, "g", [value("x", onnx.TensorProto.FLOAT, [2, 4])],
                              [value(name, onnx.TensorProto.FLOAT, None) for name in ("norms", "g_norm", "y")],
                              weights)
    assert norm_only_gemms(helper.make_model(graph)) == ["features"]


def test_calibration_frames_are_seeded_and_bounded() -> None:
    first = calibration_indices(500, 200, 100, seed=3, where="x")
    assert len(first) == 200 and len(set(first.tolist())) == 200 and first.max() < 500
    assert np.array_equal(first, calibration_indices(500, 200, 100, seed=3, where="x"))
    assert not np.array_equal(first, calibration_indices(500, 200, 100, seed=4, where="x"))
    assert len(calibration_indices(150, 200, 100, seed=0, where="x")) == 150
    with pytest.raises(QuantizeError, match="x has 99 frames"):
        calibration_indices(99, 200, 100, seed=0, where="x")
    assert [chunk_size(n) for n in (200, 101, 12)] == [10, 1, 12]

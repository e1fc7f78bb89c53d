"""`usv-train export`: the deployable graph of a small random-weights nano model reproduces PyTorch on
real (synthetic-world) frames through the runtime's own preprocessing, carries complete metadata,
and a file with missing or bad metadata is refused with the key named."""

from __future__ import annotations

import math
import re
import warnings
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from edge_runtime.inference import OnnxModel, prepare_inputs
from edge_runtime.model_metadata import MetadataError, ModelMetadata
from edge_runtime.preprocess.revp import RevpConfig
from edge_runtime.synth.world import SynthConfig, SyntheticWorld
from edge_runtime.waterscenes.schema import DETECTION_CLASSES, SEMANTIC_CLASSES
from training import cli as train_cli
from training.data.normalize import normalize_images
from training.decode import decode_outputs
from training.engine.checkpoint import Checkpoint, load_for_inference, save_checkpoint
from training.engine.config import ExperimentConfig
from training.export.export import ExportError, build_metadata, export_untrained, export_verified, untrained_network
from training.model.deform import ModulatedDeformConv2d

MODEL, SIZE, SEED = "asy-vrnet-nano", (64, 64), 0


def torch_reference(network: torch.nn.Module, image_bgr: np.ndarray, revp: np.ndarray) -> tuple[np.ndarray, ...]:
    """What evaluation computes, written out here independently of the export's wrapper."""
    rgb = torch.from_numpy(image_bgr[..., ::-1].transpose(2, 0, 1).copy())[None]
    with torch.no_grad():
        output = network(normalize_images(rgb), torch.from_numpy(revp)[None])
    decoded = decode_outputs(output.detection, network.strides)
    return (decoded.boxes_xyxy[0].numpy(), decoded.obj_logits[0].sigmoid().numpy(),
            decoded.cls_logits[0].sigmoid().numpy(), output.segmentation[0].argmax(0).numpy())


def test_onnxruntime_matches_pytorch_on_synthetic_frames(exported: Path) -> None:
    network, _ = untrained_network(MODEL, SIZE, SEED)
    model = OnnxModel(exported)
    world = SyntheticWorld(SynthConfig(width=160, height=90, seed=11))
    for index in range(3):
        image, revp = prepare_inputs(world.frame(index), model.metadata)
        assert revp.any(), "the frame should carry radar returns so the radar branch is exercised"
        got = model.run(image, revp)
        boxes, obj, cls, seg = torch_reference(network, image, revp)
        anchors = sum((SIZE[0] // s) * (SIZE[1] // s) for s in (8, 16, 32))
        assert got.boxes.shape == (anchors, 4) and got.cls.shape == (anchors, len(DETECTION_CLASSES))
        assert float(np.abs(got.boxes - boxes).max()) <= 1e-4
        assert float(np.abs(got.obj - obj).max()) <= 1e-4
        assert float(np.abs(got.cls - cls).max()) <= 1e-4
        assert got.seg_map.dtype == np.uint8 and got.seg_map.shape == (SIZE[1], SIZE[0])
        assert np.mean(got.seg_map == seg) >= 0.999


def test_deformable_conv_is_one_deformconv_node_by_default_or_gridsample_on_request(
    exported: Path, tmp_path: Path
) -> None:
    """Both graphs of the radar attention's deformable conv pass the export's own verification
    against PyTorch (export_verified raises otherwise); GridSample is for older onnxruntimes."""
    assert {n.op_type for n in onnx.load(str(exported)).graph.node} >= {"DeformConv"}
    network, info = untrained_network(MODEL, SIZE, SEED)
    metadata = build_metadata(info, {"checkpoint": None, "untrained": True}, model_version="untrained")
    portable = export_verified(network, metadata, tmp_path / "portable.onnx", verify_frames=1, deform_op="GridSample")
    operators = {n.op_type for n in onnx.load(str(portable.path)).graph.node}
    assert "GridSample" in operators and "DeformConv" not in operators
    # the caller's network keeps its own choice: the next export of it writes DeformConv again
    assert {layer.onnx_op for layer in network.modules() if isinstance(layer, ModulatedDeformConv2d)} == {"DeformConv"}
    with pytest.raises(ExportError, match="choose one of DeformConv, GridSample"):
        export_untrained(MODEL, tmp_path / "bad.onnx", input_size=SIZE, deform_op="deformconv")


def test_graph_takes_raw_bgr_pixels(exported: Path) -> None:
    """Read as BGR, not RGB: the graph itself reorders the channels (a saturated blue and green
    image, whose RGB reading is very different)."""
    model = OnnxModel(exported)
    image = np.zeros((SIZE[1], SIZE[0], 3), np.uint8)
    image[..., 0] = 255
    image[:, : SIZE[0] // 2, 1] = 200
    revp = np.zeros((4, SIZE[1], SIZE[0]), np.float32)
    network, _ = untrained_network(MODEL, SIZE, SEED)
    got = model.run(image, revp)
    boxes_if_bgr = torch_reference(network, image, revp)[0]
    boxes_if_rgb = torch_reference(network, np.ascontiguousarray(image[..., ::-1]), revp)[0]
    assert np.abs(got.boxes - boxes_if_bgr).max() <= 1e-4
    assert np.abs(got.boxes - boxes_if_rgb).max() > 1e-3


def test_every_metadata_field_reads_back(exported: Path) -> None:
    metadata = ModelMetadata.from_file(exported)
    assert metadata.model_name == MODEL and metadata.model_version == f"untrained-seed{SEED}"
    assert metadata.precision == "fp32" and metadata.quantization is None
    assert metadata.detection_classes == DETECTION_CLASSES
    assert metadata.segmentation_classes == SEMANTIC_CLASSES
    assert metadata.drivable_class == "water" and metadata.drivable_index == SEMANTIC_CLASSES.index("water")
    assert metadata.input_size == SIZE and metadata.letterbox_pad_value == 114 and metadata.radar_frames == 1
    assert metadata.revp == RevpConfig()
    assert metadata.metrics == {}
    assert metadata.source["untrained"] is True and metadata.source["init_seed"] == SEED
    assert metadata.source["config"]["model"]["name"] == MODEL
    assert metadata.source["config"]["data"]["input_size"] == list(SIZE)
    assert "git_commit" in metadata.source and "torch" in metadata.source["exporter"]
    assert metadata.schema_version == 1
    assert ModelMetadata.from_props(metadata.to_props()) == metadata


def rewrite_props(source: Path, target: Path, change: dict[str, str | None]) -> Path:
    """A copy of the model with metadata entries replaced (None = removed)."""
    proto = onnx.load(str(source))
    props = {p.key: p.value for p in proto.metadata_props}
    for key, value in change.items():
        if value is None:
            props.pop(key)
        else:
            props[key] = value
    del proto.metadata_props[:]
    for key, value in props.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(proto, str(target))
    return target


@pytest.mark.parametrize(
    ("change", "named"),
    [
        ({"usv_edge.input_size": None}, "'usv_edge.input_size' is missing"),
        ({"usv_edge.revp": '{"range_max_m": 150.0}'}, "usv_edge.revp"),
        ({"usv_edge.drivable_class": '"lava"'}, "usv_edge.drivable_class"),
        ({"usv_edge.radar_frames": "{not json"}, "'usv_edge.radar_frames' is not valid JSON"),
    ],
)
def test_bad_metadata_is_refused_naming_the_key(exported: Path, tmp_path: Path, change: dict, named: str) -> None:
    broken = rewrite_props(exported, tmp_path / "broken.onnx", change)
    with pytest.raises(MetadataError, match=re.escape(named)) as caught:
        OnnxModel(broken)
    assert str(broken) in str(caught.value)


def test_checkpoint_metadata_records_metrics_and_origin(tmp_path: Path) -> None:
    network, _ = untrained_network(MODEL, SIZE, SEED)
    config = ExperimentConfig().replace("data", input_size=list(SIZE), revp=RevpConfig(splat_radius=1).to_dict())
    checkpoint = tmp_path / "best.pt"
    trained = Checkpoint.of_weights(network.state_dict(), config, epoch=7, step=70)
    trained.metrics, trained.best_metric = {"map50_95": 0.25, "drivable_miou": math.nan}, 0.25
    save_checkpoint(checkpoint, trained)
    _, info = load_for_inference(checkpoint)
    metadata = build_metadata(info, {"checkpoint": checkpoint.name}, data_seed=3)
    assert metadata.model_version == "epoch7-step70"
    assert metadata.metrics == {"map50_95": 0.25, "drivable_miou": None}  # NaN (not measured) stays unmeasured
    assert metadata.revp.splat_radius == 1
    assert metadata.source["checkpoint"] == "best.pt" and metadata.source["data_seed"] == 3
    assert metadata.source["epoch"] == 7 and metadata.source["config"] == config.to_dict()
    assert ModelMetadata.from_props(metadata.to_props()) == metadata


def test_export_cli_errors_name_the_problem(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nope.pt"
    assert train_cli.main(["export", "--weights", str(missing), "--out", str(tmp_path / "m.onnx")]) == 2
    assert str(missing) in capsys.readouterr().err
    assert train_cli.main(["export", "--untrained", MODEL, "--size", "100x64", "--out", str(tmp_path / "m.onnx")]) == 2
    assert "multiples of 32" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()


def test_exported_graph_stores_each_constant_once_without_debug_records(exported: Path) -> None:
    proto = onnx.load(str(exported))
    contents = [(t.data_type, tuple(t.dims), t.raw_data) for t in proto.graph.initializer if t.raw_data]
    assert len(contents) == len(set(contents)), "identical initializers were stored more than once"
    assert not any(node.metadata_props or node.doc_string for node in proto.graph.node)
    # the compaction renames inputs: every node input must still resolve
    known = {t.name for t in proto.graph.initializer} | {i.name for i in proto.graph.input}
    known |= {out for node in proto.graph.node for out in node.output}
    assert all(name in known for node in proto.graph.node for name in node.input if name)


def test_export_says_each_phase_as_it_starts_and_no_harmless_warning(exported: Path) -> None:
    """It was silent for minutes but for a torch FutureWarning, and looked hung."""
    said = exported.with_suffix(".stderr").read_text()
    phases = ["loading torch and an untrained asy-vrnet-nano", "tracing asy-vrnet-nano at 64x64 HxW into ONNX",
              "traced in ", "writing ", "verifying on 3 frame(s) of the synthetic world", "verify: 100%"]
    places = [said.find(phase) for phase in phases]
    assert -1 not in places and places == sorted(places), said
    assert "Warning" not in said, said


def test_only_the_known_harmless_export_warnings_are_silenced() -> None:
    from training.export.export import quiet_exporter

    with pytest.warns(FutureWarning, match="something else") as caught, quiet_exporter():
        warnings.warn("`isinstance(treespec, LeafSpec)` is deprecated, use `isinstance(treespec, TreeSpec)`",
                      FutureWarning)
        warnings.warn("something else is deprecated", FutureWarning)
    assert [str(w.message) for w in caught] == ["something else is deprecated"]

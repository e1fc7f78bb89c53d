"""The demo models shipped in the package (docs/models.md, model card): both files are there, small
enough, self-describing, and the INT8 one carries a passed accuracy gate against the FP32 one."""

from __future__ import annotations

from edge_runtime.config import BUNDLED_MODEL
from edge_runtime.inference import OnnxModel, prepare_inputs
from edge_runtime.model_metadata import ModelMetadata
from edge_runtime.synth.world import SynthConfig, SyntheticWorld
from edge_runtime.waterscenes.schema import DETECTION_CLASSES

BUNDLED_INT8 = BUNDLED_MODEL.with_suffix(".int8.onnx")
MAX_BYTES = 20 * 1024 * 1024


def test_both_bundled_files_are_shipped_and_small() -> None:
    for path in (BUNDLED_MODEL, BUNDLED_INT8):
        assert path.is_file(), f"{path} is missing from the package"
        assert path.stat().st_size <= MAX_BYTES, f"{path}: {path.stat().st_size} bytes"


def test_bundled_metadata_describes_a_trained_model() -> None:
    fp32, int8 = ModelMetadata.from_file(BUNDLED_MODEL), ModelMetadata.from_file(BUNDLED_INT8)
    assert (fp32.precision, int8.precision) == ("fp32", "int8")
    for meta in (fp32, int8):
        assert meta.model_name == "asy-vrnet-nano"
        assert meta.detection_classes == tuple(DETECTION_CLASSES)
        assert meta.segmentation_classes[meta.drivable_index] == "water"
        assert meta.source.get("checkpoint") and meta.source.get("data_seed") == 0
        assert meta.metrics["drivable_miou"] is not None and meta.metrics["drivable_miou"] > 0.5
    assert int8.input_size == fp32.input_size and int8.revp == fp32.revp
    assert int8.quantization is not None and int8.quantization["gate"]["passed"] is True


def test_fp32_and_int8_agree_on_synthetic_frames() -> None:
    fp32, int8 = OnnxModel(BUNDLED_MODEL, intra_op_threads=1), OnnxModel(BUNDLED_INT8, intra_op_threads=1)
    world = SyntheticWorld(SynthConfig(width=640, height=360, seed=7))
    for index in range(3):
        image, radar = prepare_inputs(world.frame(index), fp32.metadata)
        a, b = fp32.run(image, radar), int8.run(image, radar)
        drivable = fp32.metadata.drivable_index
        assert ((a.seg_map == drivable) == (b.seg_map == drivable)).mean() > 0.97
        assert (a.seg_map == drivable).mean() > 0.2  # the model does see water

"""Static INT8 quantisation (QDQ) of an exported model, calibrated on training frames.

Types follow the target CPU (onnxruntime's guidance, docs/models.md): x86 without VNNI gets unsigned
activations with ``reduce_range`` (its u8 x s8 kernels would otherwise overflow 16-bit
intermediates), x86 with VNNI and ARM get signed activations; weights are signed and per channel
everywhere. The tail of the graph, from the last convolutions on (box decoding, sigmoids, the
segmentation argmax), stays FP32: those are a handful of cheap ops, and 8 bits there would round
box edges to whole pixels and scores to 1/256 right where the vessel thresholds them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from edge_runtime.model_metadata import IMAGE_INPUT, RADAR_INPUT, ModelMetadata

if TYPE_CHECKING:  # onnx, onnxruntime.quantization and torch load in quantize_model: the CLI starts fast
    import onnx

    from training.data.dataset import WaterScenesDataset

MIN_CALIBRATION_FRAMES = 100
DEFAULT_CALIBRATION_FRAMES = 200
DEFAULT_FP32_STRIDE = 4  # convolutions at stride 1-4 stay FP32 (fine_convs)
COMPUTE_OPS = ("Conv", "ConvTranspose", "MatMul", "Gemm")  # the tail: what follows the last of these
# Quantised op types. Measured on untrained nano at 320x320 (AVX2, 2 threads, side by side in one
# `usv-edge bench model` run, FP32 = 445 ms): Conv only 438 ms, + Gemm 462 ms, + constant-B MatMul
# 531 ms, + every MatMul and elementwise op far slower still (and onnxruntime's quantiser 6x slower).
# Conv + Gemm keeps INT8 within 5 % of FP32 here and quantises where VNNI / ARM dot products pay.
QUANTIZED_OPS = ("Conv", "ConvTranspose", "Gemm")
MAX_CALIBRATION_CHUNK = 16  # frames whose activations are held at once while calibrating


class QuantizeError(ValueError):
    """Quantisation cannot run as asked; the message says how to fix it."""


@dataclass(frozen=True)
class QuantTarget:
    activation_type: str  # onnxruntime.quantization.QuantType member names
    weight_type: str
    reduce_range: bool
    why: str


TARGETS: dict[str, QuantTarget] = {
    "x86": QuantTarget("QUInt8", "QInt8", True, "x86-64 without VNNI (AVX2): U8S8, reduce_range"),
    "x86-vnni": QuantTarget("QInt8", "QInt8", False, "x86-64 with AVX512-VNNI / AVX-VNNI: S8S8"),
    "arm64": QuantTarget("QInt8", "QInt8", False, "ARM64 (dot-product instructions): S8S8"),
}
METHODS: dict[str, str] = {"minmax": "MinMax", "percentile": "Percentile", "entropy": "Entropy"}  # CalibrationMethod


class _QuantizerNoise(logging.Filter):
    """onnxruntime's quantiser warns on the root logger once per tensor (hundreds of lines of
    "Axis 1 is out-of-range" for 1-D weights it then quantises per tensor): drop those."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not (record.levelno == logging.WARNING and "onnxruntime" in record.pathname
                    and "quantization" in record.pathname)


@contextlib.contextmanager
def quiet_quantizer() -> Iterator[None]:
    root, noise = logging.getLogger(), _QuantizerNoise()
    root.addFilter(noise)
    try:
        yield
    finally:
        root.removeFilter(noise)


class FrameReader:
    """onnxruntime's CalibrationDataReader protocol over chosen frames of a dataset, one per call;
    ``set_range`` lets onnxruntime calibrate in chunks so only a chunk's activations are in memory."""

    def __init__(self, dataset: "WaterScenesDataset", indices: np.ndarray, progress: bool) -> None:
        self.dataset = dataset
        self.indices = [int(i) for i in indices]
        self.start, self.end, self.position = 0, len(self.indices), 0
        self.bar = tqdm(total=len(self.indices), desc="calibrate", unit="frame", disable=not progress)

    def __len__(self) -> int:
        return len(self.indices)

    def set_range(self, start_index: int, end_index: int) -> None:
        self.start, self.end, self.position = start_index, end_index, start_index

    def get_next(self) -> dict[str, np.ndarray] | None:
        if self.position >= self.end:
            return None
        item = self.dataset[self.indices[self.position]]
        self.position += 1
        self.bar.update()
        image_bgr = np.ascontiguousarray(item["image"].permute(1, 2, 0).numpy()[..., ::-1])
        return {IMAGE_INPUT: image_bgr[None], RADAR_INPUT: item["radar"].numpy()[None]}


def calibration_indices(available: int, wanted: int, minimum: int, seed: int, where: str) -> np.ndarray:
    """``wanted`` frames drawn without replacement (all of them when fewer), at least ``minimum``."""
    if available < minimum:
        raise QuantizeError(
            f"{where} has {available} frames; calibration needs at least {minimum} representative training "
            f"frames (fewer calibrate the activation ranges on too little data): add frames, pass another "
            f"--calib-split, or lower --min-calib-frames (for smoke tests only)"
        )
    if wanted < minimum:
        raise QuantizeError(f"--calib-frames {wanted} is below --min-calib-frames {minimum}: raise --calib-frames "
                            "or lower --min-calib-frames (for smoke tests only)")
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(available, size=min(wanted, available), replace=False))


def chunk_size(frames: int) -> int:
    """The largest divisor of ``frames`` up to MAX_CALIBRATION_CHUNK (onnxruntime needs equal chunks)."""
    return max(d for d in range(1, MAX_CALIBRATION_CHUNK + 1) if frames % d == 0)


def consumer_indices(model: "onnx.ModelProto") -> dict[str, list[int]]:
    """Tensor name -> indices of the nodes that read it."""
    consumers: dict[str, list[int]] = {}
    for index, node in enumerate(model.graph.node):
        for name in node.input:
            consumers.setdefault(name, []).append(index)
    return consumers


def tail_nodes(model: "onnx.ModelProto") -> list[str]:
    """Nodes from which no convolution or matmul is reachable downstream: the last convolutions and
    the decoding after them."""
    consumers = consumer_indices(model)
    feeds_compute = [False] * len(model.graph.node)
    for index in reversed(range(len(model.graph.node))):  # ONNX graphs are topologically sorted
        node = model.graph.node[index]
        downstream = [c for name in node.output for c in consumers.get(name, [])]
        feeds_compute[index] = any(model.graph.node[c].op_type in COMPUTE_OPS or feeds_compute[c]
                                   for c in downstream)
    return [node.name for node, feeds in zip(model.graph.node, feeds_compute) if not feeds]


def fine_convs(model: "onnx.ModelProto", input_height: int, max_stride: int) -> list[str]:
    """Convolutions whose output is at ``max_stride`` or finer (output height x stride >= input height).

    The full- and quarter-resolution convolutions (deformable-attention offsets, the first RIM and
    point reducers) carry the pixel detail of the water edge: in INT8 they cost the bundled model
    1.2 points of drivable mIoU. A rule by resolution, unlike node names, survives re-export.
    Needs the shapes that ONNX shape inference (quant_pre_process) wrote into the graph."""
    if max_stride <= 0:
        return []
    shapes = {info.name: info.type.tensor_type.shape for info in [*model.graph.value_info, *model.graph.output]}
    names = []
    for node in model.graph.node:
        if node.op_type != "Conv":
            continue
        shape = shapes.get(node.output[0])
        if shape is not None and len(shape.dim) != 4:
            continue  # a 1-D convolution (ECA's, across channels) has no image resolution
        if shape is None or not shape.dim[2].HasField("dim_value"):
            raise QuantizeError(f"convolution {node.name!r} has no inferred output shape: cannot apply "
                                f"--fp32-stride (pass --fp32-stride 0 and --keep-fp32 by name)")
        if shape.dim[2].dim_value * max_stride >= input_height:
            names.append(node.name)
    return names


def norm_only_gemms(model: "onnx.ModelProto") -> list[str]:
    """Gemms whose output reaches nothing but ReduceL2 (through reshapes): the clustering's point
    features, computed only for the cosine's norms. In INT8 each dequantises its (points x heads x
    32) output again before the norm, which costs more than the INT8 product saves (side by side,
    the bundled model's INT8 ran 13.6 % slower than its FP32 with them, 7.7 % without) and rounds
    the norms."""
    consumers = consumer_indices(model)

    def only_norms(tensor: str) -> bool:
        users = [model.graph.node[index] for index in consumers.get(tensor, [])]
        return bool(users) and all(
            user.op_type == "ReduceL2" or (user.op_type == "Reshape" and only_norms(user.output[0])) for user in users
        )

    return [node.name for node in model.graph.node if node.op_type == "Gemm" and only_norms(node.output[0])]


def named_nodes(model: "onnx.ModelProto", keep_fp32: Iterable[str]) -> list[str]:
    """Node names for ``keep_fp32`` entries, each a node name or an op type (all nodes of it)."""
    names: list[str] = []
    for entry in keep_fp32:
        matches = [n.name for n in model.graph.node if n.name == entry or n.op_type == entry]
        if not matches:
            raise QuantizeError(f"--keep-fp32 {entry!r}: no node or op type of that name in the model")
        names.extend(matches)
    return names


@dataclass
class QuantizeResult:
    path: Path
    metadata: ModelMetadata  # the INT8 file's, before the gate adds its result
    calibration_frames: int
    fp32_nodes: int  # kept FP32: the tail, --fp32-stride, the norms' Gemms and --keep-fp32
    convs: int
    quantized_convs: int


def quantize_model(
    model: Path,
    calib: Path,
    out: Path,
    *,
    target: str = "x86",
    method: str = "minmax",
    split: str = "train",
    frames: int = DEFAULT_CALIBRATION_FRAMES,
    min_frames: int = MIN_CALIBRATION_FRAMES,
    seed: int = 0,
    keep_fp32: Iterable[str] = (),
    fp32_stride: int = DEFAULT_FP32_STRIDE,
    progress: bool = True,
) -> QuantizeResult:
    """Write the QDQ INT8 copy of ``model`` to ``out`` with INT8 metadata (precision, quantisation)."""
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from training.export.export import write_metadata
    from training.export.onnx_eval import evaluation_dataset

    if target not in TARGETS:
        raise QuantizeError(f"--target {target!r}: choose one of {', '.join(TARGETS)}")
    if method not in METHODS:
        raise QuantizeError(f"--method {method!r}: choose one of {', '.join(METHODS)}")
    metadata = ModelMetadata.from_file(model)
    if metadata.precision != "fp32":
        raise QuantizeError(f"{model} is already {metadata.precision}; quantise the FP32 export")
    dataset = evaluation_dataset(metadata, calib, split)
    indices = calibration_indices(len(dataset), frames, min_frames, seed, f"{calib} split {split!r}")
    settings = TARGETS[target]
    with tempfile.TemporaryDirectory(prefix="usv-quant-") as work:
        prepared = Path(work) / "prepared.onnx"
        # symbolic shape inference crashes on the ReduceMax of the clustering blocks; ONNX's is enough
        quant_pre_process(str(model), str(prepared), skip_symbolic_shape=True)
        graph = onnx.load(str(prepared))
        fine = fine_convs(graph, metadata.input_size[1], fp32_stride)
        excluded = sorted(set(tail_nodes(graph)) | set(fine) | set(norm_only_gemms(graph))
                          | set(named_nodes(graph, keep_fp32)))
        reader = FrameReader(dataset, indices, progress)
        with quiet_quantizer():
            quantize_static(
                str(prepared), str(out), reader,
                quant_format=QuantFormat.QDQ, per_channel=True, reduce_range=settings.reduce_range,
                activation_type=QuantType[settings.activation_type], weight_type=QuantType[settings.weight_type],
                calibrate_method=CalibrationMethod[METHODS[method]], op_types_to_quantize=list(QUANTIZED_OPS),
                nodes_to_exclude=excluded,
                extra_options={"CalibStridedMinMax": chunk_size(len(indices))},
            )
        reader.bar.close()
    int8 = dataclasses.replace(
        metadata, precision="int8",
        quantization=quantization_record(target, method, settings, calib, split, len(indices), seed, fp32_stride,
                                         excluded),
    )
    write_metadata(out, int8)
    convs, quantized_convs = count_quantized_convs(onnx.load(str(out)))
    return QuantizeResult(out, int8, len(indices), len(excluded), convs, quantized_convs)


def count_quantized_convs(model: "onnx.ModelProto") -> tuple[int, int]:
    """(convolutions, those whose input comes through a DequantizeLinear, i.e. run in INT8)."""
    producers = {out: node.op_type for node in model.graph.node for out in node.output}
    convs = [node for node in model.graph.node if node.op_type == "Conv"]
    return len(convs), sum(1 for node in convs if producers.get(node.input[0]) == "DequantizeLinear")


def quantization_record(target: str, method: str, settings: QuantTarget, calib: Path, split: str, frames: int,
                        seed: int, fp32_stride: int, excluded: list[str]) -> dict[str, Any]:
    """What the INT8 metadata says about how it was made (the gate adds its own result)."""
    return {
        "format": "QDQ",
        "target": target,
        "method": method,
        "activation_type": settings.activation_type,
        "weight_type": settings.weight_type,
        "per_channel": True,
        "reduce_range": settings.reduce_range,
        "op_types": list(QUANTIZED_OPS),
        "calibration": {"data": calib.name, "split": split, "frames": frames, "seed": seed},
        "fp32_stride": fp32_stride,
        "fp32_nodes": excluded,
    }

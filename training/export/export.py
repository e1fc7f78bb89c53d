"""Checkpoint -> ONNX: the deployable graph, its metadata, and proof that it computes what PyTorch does.

The graph wraps the network with everything that is per-pixel arithmetic, so the vessel feeds raw
pixels and reads decoded outputs (the layouts are in ``edge_runtime.inference``): BGR NHWC uint8 ->
RGB NCHW -> ``normalize_images`` (the one normalisation) -> ASY-VRNet -> ``decode_outputs`` (the one
decoding) -> sigmoid, and the segmentation argmax. Exported with the dynamo exporter, batch 1,
static shapes, weights inside the file (``quant_pre_process`` cannot read external data).
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import math
import os
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from torch import Tensor, nn
from tqdm import tqdm

import edge_runtime
from edge_runtime.inference import OnnxModel, prepare_inputs
from edge_runtime.model_metadata import IMAGE_INPUT, LOGIT_OUTPUTS, OUTPUTS, RADAR_INPUT, ModelMetadata
from edge_runtime.waterscenes.schema import SEMANTIC_CLASSES, WATER_CLASS, Sample
from training.data.dataset import IMAGE_PAD_VALUE
from training.data.normalize import normalize_images
from training.decode import decode_outputs
from training.engine.checkpoint import CheckpointInfo
from training.evaluation.evaluator import detection_class_names
from training.model.config import ONNX_DEFORM_OPS
from training.model.deform import onnx_op_of

SIZE_MULTIPLE = 32
# What "matches PyTorch" means for an FP32 export: float32 rounding, nothing more.
BOX_TOLERANCE_PX = 1e-2
SCORE_TOLERANCE = 1e-4
SEG_AGREEMENT_MIN = 0.999  # argmax may flip on exact ties of two logits, nowhere else
SYNTHETIC_FRAME_SIZE = (640, 360)
# Warnings the exporter gives on every export that say nothing about this model: torch's own pytree
# code using a class torch deprecated (fixed inside torch, nothing to do here).
HARMLESS_EXPORT_WARNINGS = ((FutureWarning, r"`isinstance\(treespec, LeafSpec\)` is deprecated"),)

Say = Callable[[str], None]  # where the export tells which phase it starts (the CLI: a line on stderr)


def silent(_: str) -> None:
    """The ``say`` of library callers and tests: no phase lines."""


def say_on_stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


class ExportError(RuntimeError):
    """The export could not be made as asked; the message says what to do."""


class VerificationError(ExportError):
    """The exported file does not compute what PyTorch computes."""


class DeployableGraph(nn.Module):
    """The network plus the input conversion and output decoding the vessel would otherwise do."""

    def __init__(self, network: nn.Module) -> None:
        super().__init__()
        if int(network.num_seg_classes) > 255:
            raise ExportError(f"{network.num_seg_classes} segmentation classes do not fit the uint8 seg_map")
        self.network = network
        self.strides = tuple(network.strides)

    def forward(self, image_bgr: Tensor, radar: Tensor) -> tuple[Tensor, ...]:
        """(B, H, W, 3) uint8 BGR and (B, 4, H, W) REVP -> OUTPUTS + LOGIT_OUTPUTS."""
        # contiguous: a permuted NHWC tensor would run the eager network channels-last, 10x slower
        # (the exported graph is unaffected)
        rgb = image_bgr.permute(0, 3, 1, 2).flip(1).contiguous()  # flipping NCHW planes: 3.5x faster in onnxruntime
        output = self.network(normalize_images(rgb), radar)
        decoded = decode_outputs(output.detection, self.strides)
        seg_logits = output.segmentation
        seg_map = seg_logits.argmax(dim=1).to(torch.uint8)
        return (decoded.boxes_xyxy, decoded.obj_logits.sigmoid(), decoded.cls_logits.sigmoid(), seg_map,
                decoded.obj_logits, decoded.cls_logits, seg_logits)


def git_commit() -> str | None:
    """The commit of the code doing the export, "-dirty" when the work tree has changes; None outside git."""
    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("-dirty" if dirty else "")


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def finite_metrics(metrics: dict[str, Any]) -> dict[str, float | None]:
    """Numeric metrics only, NaN (nothing measured) as None: JSON has no NaN."""
    return {
        str(name): (float(value) if math.isfinite(value) else None)
        for name, value in metrics.items()
        if isinstance(value, (int, float)) and not isinstance(value, bool)
    }


def build_metadata(
    info: CheckpointInfo,
    origin: dict[str, Any],
    *,
    input_size: tuple[int, int] | None = None,
    model_version: str | None = None,
    data_seed: int | None = None,
) -> ModelMetadata:
    """FP32 metadata of an export; ``origin`` says where the weights came from, ``input_size``
    (w, h) defaults to the training size."""
    if info.num_seg_classes != len(SEMANTIC_CLASSES):
        raise ExportError(
            f"the model segments {info.num_seg_classes} classes, but the runtime must know which one is "
            f"water: export models of the {len(SEMANTIC_CLASSES)} SEMANTIC_CLASSES {SEMANTIC_CLASSES}"
        )
    return ModelMetadata(
        model_name=info.model_name,
        model_version=model_version or f"epoch{info.epoch}-step{info.step}",
        precision="fp32",
        detection_classes=detection_class_names(info.num_classes),
        segmentation_classes=SEMANTIC_CLASSES,
        drivable_class=WATER_CLASS,
        input_size=tuple(input_size or info.input_size),
        letterbox_pad_value=IMAGE_PAD_VALUE,
        radar_frames=info.radar_frames,
        revp=info.revp,
        metrics=finite_metrics(info.metrics),
        source={
            **origin,
            "epoch": info.epoch,
            "step": info.step,
            "weights": info.weights,
            "config": info.config,
            "train_seed": info.config.get("train", {}).get("seed"),
            "data_seed": data_seed,
            "git_commit": git_commit(),
            "exporter": f"usv-edge {edge_runtime.__version__}, torch {torch.__version__}, onnx {onnx.__version__}",
        },
    )


def untrained_network(
    name: str, input_size: tuple[int, int], seed: int, switches: dict[str, Any] | None = None
) -> tuple[nn.Module, CheckpointInfo]:
    """A randomly initialised model (seeded, global RNG untouched; ``switches``: ModelConfig fields)
    and the info a checkpoint would give: for timing and for tests before any training has run."""
    from training.engine.checkpoint import build_model_from_config
    from training.engine.config import ExperimentConfig

    config = ExperimentConfig().replace("model", name=name, switches=dict(switches or {}))
    config = config.replace("data", input_size=list(input_size))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        network = build_model_from_config(config).eval()
    info = CheckpointInfo(
        model_name=name, input_size=config.data.input_size, radar_frames=config.data.radar_frames,
        revp=config.data.revp, num_classes=config.model.num_classes,
        num_seg_classes=config.model.num_seg_classes, metrics={}, config=config.to_dict(), epoch=0, step=0,
        best_metric=None, weights="untrained",
    )
    return network, info


def check_size(input_size: tuple[int, int]) -> None:
    width, height = input_size
    if width % SIZE_MULTIPLE or height % SIZE_MULTIPLE:
        raise ExportError(
            f"input size {height}x{width} (HxW): both sides must be multiples of {SIZE_MULTIPLE}, e.g. 320x320 or 384x640"
        )


def compact_graph(proto: onnx.ModelProto) -> None:
    """Shrink an exported graph without changing what it computes: drop the exporter's per-node
    debug records (stack traces, FX names) and store each distinct constant once. The exporter
    folds every use of a shape-derived index tensor into its own copy, which at 320 input adds
    megabytes the vessel's disk and the 20 MB bundle limit do not have."""
    for node in proto.graph.node:
        del node.metadata_props[:]
        node.doc_string = ""
    first_of: dict[tuple[int, tuple[int, ...], bytes], str] = {}
    renamed: dict[str, str] = {}
    kept = []
    for tensor in proto.graph.initializer:
        key = (tensor.data_type, tuple(tensor.dims), tensor.raw_data)
        if tensor.raw_data and key in first_of:
            renamed[tensor.name] = first_of[key]
        else:
            first_of.setdefault(key, tensor.name)
            kept.append(tensor)
    if not renamed:
        return
    del proto.graph.initializer[:]
    proto.graph.initializer.extend(kept)
    for node in proto.graph.node:
        for i, name in enumerate(node.input):
            if name in renamed:
                node.input[i] = renamed[name]


def write_metadata(path: Path, metadata: ModelMetadata) -> None:
    """Replace the file's ``usv_edge.*`` metadata entries with ``metadata``'s (and compact the graph)."""
    proto = onnx.load(str(path))
    compact_graph(proto)
    kept = [(p.key, p.value) for p in proto.metadata_props if not p.key.startswith("usv_edge.")]
    del proto.metadata_props[:]
    for key, value in [*kept, *metadata.to_props().items()]:
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(proto, str(path))


@contextlib.contextmanager
def quiet_exporter() -> Iterator[None]:
    """The dynamo exporter warns that torchvision's ops are not registered, and torch's pytree code
    gives ``HARMLESS_EXPORT_WARNINGS``: irrelevant here, and noisy. Only those are silenced."""
    logger = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            for category, message in HARMLESS_EXPORT_WARNINGS:
                warnings.filterwarnings("ignore", message=message, category=category)
            yield
    finally:
        logger.setLevel(level)


def export_model(network: nn.Module, out: Path, metadata: ModelMetadata, deform_op: str = ONNX_DEFORM_OPS[0],
                 say: Say = silent) -> Path:
    """Write the deployable graph of ``network`` (eval mode, CPU) at ``metadata.input_size`` to ``out``,
    its deformable convolutions as ``deform_op`` (training.model.deform.ONNX_DEFORM_OPS); ``say``
    hears each phase as it starts (tracing takes minutes on a small CPU, and shows no progress)."""
    check_size(metadata.input_size)
    if deform_op not in ONNX_DEFORM_OPS:
        raise ExportError(f"deform op {deform_op!r}: choose one of {', '.join(ONNX_DEFORM_OPS)}")
    width, height = metadata.input_size
    graph = DeployableGraph(network.eval().cpu()).eval()
    example = (torch.full((1, height, width, 3), 114, dtype=torch.uint8), torch.zeros(1, 4, height, width))
    out.parent.mkdir(parents=True, exist_ok=True)
    say(f"tracing {metadata.model_name} at {height}x{width} HxW into ONNX (torch.onnx dynamo exporter; "
        "a minute or several on a CPU, without progress to show)")
    started = time.monotonic()
    with onnx_op_of(network, deform_op), quiet_exporter(), torch.no_grad():
        program = torch.onnx.export(
            graph, example, dynamo=True, external_data=False, verbose=False,
            input_names=[IMAGE_INPUT, RADAR_INPUT], output_names=[*OUTPUTS, *LOGIT_OUTPUTS],
        )
    if program is None:
        raise ExportError("torch.onnx.export returned no program; torch >= 2.6 with the dynamo exporter is needed")
    say(f"traced in {time.monotonic() - started:.0f} s; writing {out} (constants stored once, metadata)")
    program.save(str(out), external_data=False)
    write_metadata(out, metadata)
    return out


@dataclass
class Verification:
    """How far onnxruntime's outputs are from PyTorch's on the same frames."""

    frames: int
    boxes_max_abs: float  # pixels
    scores_max_abs: float  # obj and cls probabilities
    seg_agreement: float  # fraction of pixels with the same class

    @property
    def passed(self) -> bool:
        return (self.boxes_max_abs <= BOX_TOLERANCE_PX and self.scores_max_abs <= SCORE_TOLERANCE
                and self.seg_agreement >= SEG_AGREEMENT_MIN)

    def summary(self) -> str:
        return (f"onnxruntime vs PyTorch on {self.frames} frame(s): boxes max |diff| {self.boxes_max_abs:.3g} px "
                f"(<= {BOX_TOLERANCE_PX:g}), scores max |diff| {self.scores_max_abs:.3g} (<= {SCORE_TOLERANCE:g}), "
                f"segmentation agreement {100 * self.seg_agreement:.3f} % (>= {100 * SEG_AGREEMENT_MIN:g} %)")


@torch.no_grad()
def reference_outputs(network: nn.Module, image_bgr: np.ndarray, revp: np.ndarray) -> tuple[np.ndarray, ...]:
    """What training and evaluation compute for one frame: boxes, obj, cls, seg_map (no graph wrapper)."""
    rgb = torch.from_numpy(np.ascontiguousarray(image_bgr[..., ::-1].transpose(2, 0, 1)))[None]
    output = network(normalize_images(rgb), torch.from_numpy(revp)[None])
    decoded = decode_outputs(output.detection, network.strides)
    return (decoded.boxes_xyxy[0].numpy(), decoded.obj_logits[0].sigmoid().numpy(),
            decoded.cls_logits[0].sigmoid().numpy(), output.segmentation[0].argmax(dim=0).numpy())


def verify(network: nn.Module, model: OnnxModel, samples: Sequence[Sample], progress: bool = False) -> Verification:
    """Run both on every sample, preprocessed by the runtime's own code (a bar on stderr with ``progress``)."""
    if not samples:
        raise ExportError("verification needs at least one frame")
    network.eval()
    boxes_diffs, score_diffs = [], []  # np.max, unlike max(), lets a NaN through to fail the check
    agree = pixels = 0
    for sample in tqdm(samples, desc="verify", unit="frame", disable=not progress, file=sys.stderr):
        image, revp = prepare_inputs(sample, model.metadata)
        got = model.run(image, revp)
        boxes, obj, cls, seg = reference_outputs(network, image, revp)
        boxes_diffs.append(np.abs(got.boxes - boxes).max())
        score_diffs += [np.abs(got.obj - obj).max(), np.abs(got.cls - cls).max()]
        agree += int((got.seg_map.astype(np.int64) == seg).sum())
        pixels += seg.size
    return Verification(len(samples), float(np.max(boxes_diffs)), float(np.max(score_diffs)), agree / pixels)


def verification_samples(data: Path | None, count: int, radar_frames: int, *, split: str = "val",
                         seed: int = 0) -> list[Sample]:
    """``count`` frames of ``data``'s split (its first ones), else of the synthetic world."""
    if data is not None:
        from edge_runtime.waterscenes.reader import WaterScenes

        scenes = WaterScenes(data)
        ids = scenes.ids(split)
        if not ids:
            raise ExportError(f"{data}: split {split!r} lists no frames to verify the export on; pass --split")
        return [scenes.load(frame_id, radar_frames) for frame_id in ids[:count]]
    from edge_runtime.synth.world import SynthConfig, SyntheticWorld

    width, height = SYNTHETIC_FRAME_SIZE
    world = SyntheticWorld(SynthConfig(width=width, height=height, seed=seed))
    return [world.frame(index) for index in range(count)]


@dataclass
class ExportResult:
    path: Path
    metadata: ModelMetadata
    verification: Verification


def unverified_path(out: Path) -> Path:
    return out.with_name(out.stem + ".unverified" + out.suffix)


def export_verified(
    network: nn.Module, metadata: ModelMetadata, out: Path, *, data: Path | None = None, split: str = "val",
    verify_frames: int = 3, deform_op: str = ONNX_DEFORM_OPS[0], say: Say = silent, progress: bool = False,
) -> ExportResult:
    """Export and check the file against PyTorch on ``verify_frames`` frames of ``data`` (else synthetic),
    telling ``say`` each phase as it starts, with a bar over the frames when ``progress``.

    The graph reaches ``out`` only once it matches; a mismatching one is left at
    ``NAME.unverified.onnx`` for inspection and ExportError says by how much it differs.
    """
    staging = unverified_path(out)
    export_model(network, staging, metadata, deform_op, say)
    where = f"{data} split {split}" if data is not None else "the synthetic world"
    say(f"verifying on {verify_frames} frame(s) of {where}: onnxruntime against PyTorch")
    samples = verification_samples(data, verify_frames, metadata.radar_frames, split=split)
    verification = verify(network, OnnxModel(staging), samples, progress)
    if not verification.passed:
        raise VerificationError(f"{staging}: {verification.summary()}: the export does not reproduce PyTorch; "
                          f"do not deploy it (report the model and torch/onnxruntime versions)")
    os.replace(staging, out)
    return ExportResult(out, metadata, verification)


def export_checkpoint(
    weights: Path,
    out: Path,
    *,
    input_size: tuple[int, int] | None = None,
    model_version: str | None = None,
    data_seed: int | None = None,
    **verify_options: Any,
) -> ExportResult:
    """Export a checkpoint's weights (EMA when it has them), verified (``export_verified``)."""
    from training.engine.checkpoint import load_for_inference

    network, info = load_for_inference(weights)
    origin = {"checkpoint": weights.name, "checkpoint_sha256": file_sha256(weights)}
    metadata = build_metadata(info, origin, input_size=input_size, model_version=model_version, data_seed=data_seed)
    return export_verified(network, metadata, out, **verify_options)


def export_untrained(
    name: str, out: Path, *, input_size: tuple[int, int] = (320, 320), seed: int = 0,
    switches: dict[str, Any] | None = None, **verify_options: Any
) -> ExportResult:
    """Export a randomly initialised ``name`` (see ``untrained_network``), verified like any export."""
    network, info = untrained_network(name, input_size, seed, switches)
    metadata = build_metadata(info, {"checkpoint": None, "untrained": True, "init_seed": seed},
                              model_version=f"untrained-seed{seed}")
    return export_verified(network, metadata, out, **verify_options)

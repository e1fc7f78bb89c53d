"""What an exported model says about itself: the runtime feeds and reads a model only from this.

`usv-train export` writes one ``metadata_props`` entry per field, key ``usv_edge.<field>``, value
JSON (so Netron and ``onnx`` show it readably, and a missing or bad entry is named exactly). The
runtime reads them back through onnxruntime (``custom_metadata_map``), never through ``onnx``,
which the vessel does not install. Reading is strict: a missing key, bad JSON or a value of the
wrong type is a ``MetadataError`` naming the file and the key, because a defaulted input size,
class list or REVP constant would feed the model data it was not trained on, or mislabel what it
sees, without any error.

Keys (docs/models.md has the full table): schema_version, model_name, model_version, precision,
detection_classes, segmentation_classes, drivable_class, input_size ([width, height]),
letterbox_pad_value, radar_frames, revp (``RevpConfig.to_dict()``), metrics (the checkpoint's
validation headline; null = not measured), source (checkpoint, config, data seed, git commit),
quantization (null for FP32; target, method, calibration and the accuracy gate's result for INT8).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from edge_runtime.preprocess.revp import RevpConfig

# The graph's I/O names (layouts in edge_runtime.inference); here so that light modules can name them.
IMAGE_INPUT = "image"
RADAR_INPUT = "radar"
OUTPUTS = ("boxes", "obj", "cls", "seg_map")
LOGIT_OUTPUTS = ("obj_logits", "cls_logits", "seg_logits")

KEY_PREFIX = "usv_edge."
SCHEMA_VERSION = 1
PRECISIONS = ("fp32", "int8")
RADAR_FRAME_CHOICES = (1, 3, 5)


class MetadataError(ValueError):
    """A model file whose metadata cannot be trusted; the message names the file and the key."""


@dataclass(frozen=True)
class ModelMetadata:
    """Everything the runtime needs to feed the model and read its outputs, and where it came from."""

    model_name: str
    model_version: str
    precision: str  # "fp32" or "int8"
    detection_classes: tuple[str, ...]
    segmentation_classes: tuple[str, ...]
    drivable_class: str  # the segmentation class the boat may drive on (water)
    input_size: tuple[int, int]  # (width, height) of the letterboxed input
    letterbox_pad_value: int  # grey of the letterbox padding the model was trained with
    radar_frames: int  # radar frames accumulated into one REVP map (1, 3 or 5)
    revp: RevpConfig
    metrics: dict[str, float | None]  # validation headline (map50_95, drivable_miou, ...)
    source: dict[str, Any]  # checkpoint, epoch, step, config, data_seed, git_commit, exporter
    quantization: dict[str, Any] | None = None  # None for FP32
    schema_version: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        _check_fields(self)

    @property
    def drivable_index(self) -> int:
        """Index of the drivable class in the segmentation map."""
        return self.segmentation_classes.index(self.drivable_class)

    def to_props(self) -> dict[str, str]:
        """``metadata_props`` entries: ``usv_edge.<field>`` -> JSON."""
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values["revp"] = self.revp.to_dict()
        return {KEY_PREFIX + name: json.dumps(json_form(value), sort_keys=True, allow_nan=False)
                for name, value in values.items()}

    @classmethod
    def from_props(cls, props: Mapping[str, str], source: str = "model") -> "ModelMetadata":
        """Parse ``usv_edge.*`` entries (other keys are ignored); errors name ``source`` and the key."""
        values: dict[str, Any] = {}
        for f in fields(cls):
            key = KEY_PREFIX + f.name
            if key not in props:
                if f.name == "quantization":  # optional: FP32 models may leave it out
                    continue
                raise MetadataError(
                    f"{source}: metadata key {key!r} is missing; this file was not written by "
                    f"`usv-train export` (or by an older version): re-export it from its checkpoint"
                )
            try:
                values[f.name] = json.loads(props[key])
            except json.JSONDecodeError as error:
                raise MetadataError(f"{source}: metadata key {key!r} is not valid JSON ({error})") from None
        version = values["schema_version"]
        if not _is_int(version) or not 1 <= version <= SCHEMA_VERSION:
            raise MetadataError(
                f"{source}: metadata key {KEY_PREFIX}schema_version is {version!r}; this usv-edge reads "
                f"versions 1..{SCHEMA_VERSION}: upgrade usv-edge or re-export the model"
            )
        try:
            for name in ("detection_classes", "segmentation_classes", "input_size"):
                if not isinstance(values[name], list):
                    raise FieldError(name, f"expected a JSON array, got {values[name]!r}")
                values[name] = tuple(values[name])
            if not isinstance(values["revp"], dict):
                raise FieldError("revp", f"expected a JSON object, got {values['revp']!r}")
            try:
                values["revp"] = RevpConfig.from_dict(values["revp"])
            except ValueError as error:
                raise FieldError("revp", str(error)) from None
            return cls(**values)
        except FieldError as error:
            raise MetadataError(f"{source}: metadata key {KEY_PREFIX}{error.field}: {error.detail}") from None

    @classmethod
    def from_session(cls, session: Any, source: str = "model") -> "ModelMetadata":
        """From an ``onnxruntime.InferenceSession`` (what the runtime already holds)."""
        return cls.from_props(session.get_modelmeta().custom_metadata_map, source)

    @classmethod
    def from_file(cls, path: str | Path) -> "ModelMetadata":
        """From an ONNX file, through onnxruntime with graph optimisation off (fast, no ``onnx`` needed)."""
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise MetadataError(f"{path}: no such model file")
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        options.intra_op_num_threads = 1
        try:
            session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as error:  # onnxruntime raises its own exception types for bad files
            raise MetadataError(f"{path}: not a loadable ONNX model ({type(error).__name__}: {error})") from None
        return cls.from_session(session, str(path))


class FieldError(MetadataError):
    """One field of the metadata is wrong; ``field`` names it."""

    def __init__(self, field: str, detail: str) -> None:
        super().__init__(f"{field}: {detail}")
        self.field, self.detail = field, detail


def json_form(value: Any) -> Any:
    """Mappings with string keys and tuples as lists, recursively: the form JSON and TOML tables take
    (model metadata here, experiment configs in training)."""
    if isinstance(value, Mapping):
        return {str(k): json_form(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_form(v) for v in value]
    return value


def _names(value: Any, field: str) -> tuple[str, ...]:
    if not (isinstance(value, tuple) and value and all(isinstance(v, str) and v for v in value)):
        raise FieldError(field, f"expected a non-empty list of class names, got {value!r}")
    if len(set(value)) != len(value):
        raise FieldError(field, f"class names repeat: {list(value)}")
    return value


def _check_fields(metadata: ModelMetadata) -> None:
    """Types and cross-field rules; a FieldError names the field."""
    for name in ("model_name", "model_version"):
        if not (isinstance(getattr(metadata, name), str) and getattr(metadata, name)):
            raise FieldError(name, f"expected a non-empty string, got {getattr(metadata, name)!r}")
    if metadata.precision not in PRECISIONS:
        raise FieldError("precision", f"expected one of {PRECISIONS}, got {metadata.precision!r}")
    _names(metadata.detection_classes, "detection_classes")
    _names(metadata.segmentation_classes, "segmentation_classes")
    if metadata.drivable_class not in metadata.segmentation_classes:
        raise FieldError(
            "drivable_class",
            f"{metadata.drivable_class!r} is not one of the segmentation classes {list(metadata.segmentation_classes)}",
        )
    size = metadata.input_size
    if not (isinstance(size, tuple) and len(size) == 2 and all(_is_int(v) and v > 0 for v in size)):
        raise FieldError("input_size", f"expected [width, height] of positive integers, got {size!r}")
    pad = metadata.letterbox_pad_value
    if not (_is_int(pad) and 0 <= pad <= 255):
        raise FieldError("letterbox_pad_value", f"expected an integer 0..255, got {pad!r}")
    if metadata.radar_frames not in RADAR_FRAME_CHOICES or not _is_int(metadata.radar_frames):
        raise FieldError("radar_frames", f"expected one of {RADAR_FRAME_CHOICES}, got {metadata.radar_frames!r}")
    if not isinstance(metadata.revp, RevpConfig):
        raise FieldError("revp", f"expected a RevpConfig, got {type(metadata.revp).__name__}")
    if not isinstance(metadata.metrics, dict) or not all(
        isinstance(k, str) and (v is None or (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)))
        for k, v in metadata.metrics.items()
    ):
        raise FieldError("metrics", f"expected an object of metric name -> finite number or null, got {metadata.metrics!r}")
    if not isinstance(metadata.source, dict):
        raise FieldError("source", f"expected an object, got {metadata.source!r}")
    if metadata.quantization is not None and not isinstance(metadata.quantization, dict):
        raise FieldError("quantization", f"expected an object or null, got {metadata.quantization!r}")
    if (metadata.precision == "int8") != (metadata.quantization is not None):
        raise FieldError("quantization", f"must be set exactly when precision is int8 (precision is {metadata.precision!r})")
    if not _is_int(metadata.schema_version):
        raise FieldError("schema_version", f"expected an integer, got {metadata.schema_version!r}")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)

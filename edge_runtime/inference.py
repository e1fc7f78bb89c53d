"""Running an exported ASY-VRNet: one onnxruntime session, its metadata, and the graph's I/O contract.

The graph (written by `usv-train export`, docs/models.md) takes what the runtime's preprocessing
already has, so the vessel does no per-pixel work in Python:

- ``image``  uint8 (1, H, W, 3): the letterboxed camera image, BGR, exactly as OpenCV gives it;
  the graph reorders to RGB NCHW and normalises (ImageNet mean/std) itself.
- ``radar``  float32 (1, 4, H, W): the REVP map of ``edge_runtime.preprocess.revp``.

Outputs, for A anchors over the three strides, in input pixels and before NMS:
``boxes`` (1, A, 4) xyxy, ``obj`` (1, A) and ``cls`` (1, A, nc) probabilities, ``seg_map`` uint8
(1, H, W) segmentation class per pixel; and the logits ``obj_logits``, ``cls_logits``,
``seg_logits`` (1, C, H, W) for whoever wants them (``OnnxModel.run`` does not fetch them).

Execution providers come from configuration (CPU by default). A provider this onnxruntime build
does not have, or that fails to start, falls back to CPU with one warning line; a name no
onnxruntime knows is an error. Providers that ship as a plugin library in a package of their own
(OpenVINO: ``onnxruntime-ep-openvino``, the ``openvino`` extra) are loaded into onnxruntime when
first asked for.
"""

from __future__ import annotations

import importlib
import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import onnxruntime as ort

from edge_runtime.model_metadata import IMAGE_INPUT, OUTPUTS, RADAR_INPUT, ModelMetadata
from edge_runtime.preprocess.letterbox import letterbox_transform
from edge_runtime.preprocess.revp import revp_map
from edge_runtime.waterscenes.schema import Sample

log = logging.getLogger(__name__)

RADAR_CHANNELS = 4
CPU = "CPUExecutionProvider"
OPENVINO = "OpenVINOExecutionProvider"

# A provider as onnxruntime takes it: a name, or (name, options).
ProviderSpec = str | tuple[str, Mapping[str, Any]]

# Providers shipped as a plugin library (onnxruntime >= 1.23 loads them at run time): the package
# that has the library, and what to install.
PLUGIN_PACKAGES: dict[str, tuple[str, str]] = {
    OPENVINO: ("onnxruntime_ep_openvino", "pip install 'usv-edge[openvino]' (onnxruntime-ep-openvino)"),
}
# Plugin providers this process loaded; their sessions are built from devices, not from names.
_loaded_plugins: set[str] = set()


class ModelLoadError(ValueError):
    """A model file onnxruntime cannot load, or whose inputs and outputs are not the contract."""


class ModelInputError(ValueError):
    """An input array that does not fit the model; the message says which and what it needs."""


class RawOutputs(NamedTuple):
    """One frame's model outputs, batch dimension removed (what ``postprocess`` takes)."""

    boxes: np.ndarray  # (A, 4) float32 xyxy input pixels
    obj: np.ndarray  # (A,) float32 probability
    cls: np.ndarray  # (A, nc) float32 probabilities
    seg_map: np.ndarray  # (H, W) uint8 segmentation class indices


def provider_name(spec: ProviderSpec) -> str:
    return spec if isinstance(spec, str) else spec[0]


def canonical_provider(name: str) -> str:
    """onnxruntime's spelling of a provider: exact names, or short ones like "cuda", "tensorrt"."""
    known = ort.get_all_providers()
    if name in known:
        return name
    short = {p.lower().removesuffix("executionprovider"): p for p in known}
    key = name.lower().removesuffix("executionprovider")
    if key in short:
        return short[key]
    raise ValueError(
        f"unknown execution provider {name!r}; onnxruntime knows {', '.join(known)} "
        f"(short forms like 'cuda', 'tensorrt', 'openvino' work too)"
    )


def load_plugin(name: str) -> None:
    """Load a plugin provider's library into onnxruntime once per process, if its package is installed."""
    if name not in PLUGIN_PACKAGES or name in _loaded_plugins or name in ort.get_available_providers():
        return  # not a plugin, loaded already, or built into this onnxruntime
    package, _ = PLUGIN_PACKAGES[name]
    try:
        library = importlib.import_module(package).get_library_path()
    except ImportError:
        return  # reported as not available, with the install hint
    ort.register_execution_provider_library(name, library)
    _loaded_plugins.add(name)


def plugin_hint(name: str) -> str:
    """Why a plugin provider is missing: its package is not installed, or it is and its library
    found no device it supports here (OpenVINO's plugin 1.8 discovers Intel hardware only, so on an
    AMD CPU it registers and offers nothing; onnxruntime pull request 31981)."""
    package_name, install = PLUGIN_PACKAGES[name]
    if name in _loaded_plugins:
        return f"{package_name} is installed but found no device it supports on this machine"
    return f"to add it: {install}"


def resolve_providers(requested: Sequence[ProviderSpec]) -> list[ProviderSpec]:
    """The requested providers this build has, in order, CPU last; a missing one is logged once."""
    if isinstance(requested, str):
        requested = [requested]  # one name given where a list was expected
    specs = [
        (canonical_provider(provider_name(s)), dict(s[1])) if not isinstance(s, str) else canonical_provider(s)
        for s in requested
    ]
    for spec in specs:
        load_plugin(provider_name(spec))
    available = set(ort.get_available_providers())
    usable = [s for s in specs if provider_name(s) in available]
    missing = [provider_name(s) for s in specs if provider_name(s) not in available]
    if missing:
        hints = [plugin_hint(name) for name in missing if name in PLUGIN_PACKAGES]
        log.warning(
            "execution provider(s) %s not available in this onnxruntime build (it has %s); using %s%s",
            ", ".join(missing), ", ".join(sorted(available)), ", ".join([provider_name(s) for s in usable] or [CPU]),
            f" ({'; '.join(hints)})" if hints else "",
        )
    if CPU not in [provider_name(s) for s in usable]:
        usable.append(CPU)
    return usable


def session_options(intra_op_threads: int, spinning: bool) -> ort.SessionOptions:
    """Explicit threads, no idle spinning unless asked: the runtime shares few cores with other processes."""
    if not (isinstance(intra_op_threads, int) and intra_op_threads >= 1):
        raise ValueError(f"intra_op_threads must be a positive integer, got {intra_op_threads!r}")
    options = ort.SessionOptions()
    options.intra_op_num_threads = intra_op_threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    options.add_session_config_entry("session.inter_op.allow_spinning", "1" if spinning else "0")
    return options


def add_plugin_provider(options: ort.SessionOptions, spec: ProviderSpec, threads: int) -> bool:
    """Put a loaded plugin provider on ``options`` for the device its ``device_type`` option names
    (CPU by default); False, with one warning line, when the machine has no such device.

    OpenVINO on a CPU with bf16 units (AMX, AVX512-BF16) computes in bf16 unless told otherwise:
    not the model that export verified and the accuracy gate measured. So it is pinned to f32 and
    to the session's thread count unless the options carry their own ``load_config``."""
    name = provider_name(spec)
    provider_options = {} if isinstance(spec, str) else dict(spec[1])
    device_type = str(provider_options.pop("device_type", "CPU")).upper()
    devices = [d for d in ort.get_ep_devices() if d.ep_name == name and d.device.type.name == device_type]
    if not devices:
        found = sorted({d.device.type.name for d in ort.get_ep_devices() if d.ep_name == name})
        log.warning("execution provider %s has no %s device here (it has %s); using %s",
                    name, device_type, ", ".join(found) or "none", CPU)
        return False
    if name == OPENVINO and "load_config" not in provider_options:
        pinned = {"INFERENCE_PRECISION_HINT": "f32", "INFERENCE_NUM_THREADS": str(threads)}
        provider_options["load_config"] = json.dumps({device_type: pinned})
    options.add_provider_for_devices(devices[:1], {key: str(value) for key, value in provider_options.items()})
    return True


def create_session(
    path: str | Path,
    *,
    providers: Sequence[ProviderSpec] = (CPU,),
    intra_op_threads: int = 2,
    spinning: bool = False,
) -> tuple[ort.InferenceSession, ModelMetadata]:
    """A session on the first usable provider and the model's checked metadata and I/O."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such model file (export one with `usv-train export`)")
    chosen = resolve_providers(providers)
    options = session_options(intra_op_threads, spinning)
    plugins = [s for s in chosen if provider_name(s) in _loaded_plugins]
    if plugins:  # onnxruntime takes plugin providers by device, and then no list of names
        skipped = [provider_name(s) for s in chosen if s not in plugins and provider_name(s) != CPU]
        if skipped:
            log.warning("execution provider(s) %s not used: a session with plugin provider %s falls back to %s only",
                        ", ".join(skipped), provider_name(plugins[0]), CPU)
        chosen = [s for s in plugins if add_plugin_provider(options, s, intra_op_threads)] + [CPU]
    by_device = provider_name(chosen[0]) in _loaded_plugins
    try:
        session = ort.InferenceSession(str(path), options, **({} if by_device else {"providers": chosen}))
    except Exception as error:  # onnxruntime raises its own exception types
        raise ModelLoadError(f"{path}: onnxruntime cannot load this model ({type(error).__name__}: {error})") from None
    active = session.get_providers()
    failed = [provider_name(s) for s in chosen if provider_name(s) not in active]
    if failed:  # available in the build but did not start (no device, missing driver library)
        log.warning("execution provider(s) %s failed to start for %s; running on %s",
                    ", ".join(failed), path, ", ".join(active))
    metadata = ModelMetadata.from_session(session, str(path))
    check_io(session, metadata, str(path))
    return session, metadata


def check_io(session: ort.InferenceSession, metadata: ModelMetadata, source: str) -> None:
    """The graph's inputs and outputs are the contract of this module, at the metadata's input size."""
    width, height = metadata.input_size
    expected = {
        IMAGE_INPUT: ("tensor(uint8)", [1, height, width, 3]),
        RADAR_INPUT: ("tensor(float)", [1, RADAR_CHANNELS, height, width]),
    }
    inputs = {i.name: i for i in session.get_inputs()}
    for name, (dtype, shape) in expected.items():
        got = inputs.get(name)
        if got is None or got.type != dtype or list(got.shape) != shape:
            found = f"{got.type} {list(got.shape)}" if got is not None else "no such input"
            raise ModelLoadError(
                f"{source}: input {name!r} should be {dtype} {shape} (metadata input_size {width}x{height}), "
                f"found {found}; re-export the model with `usv-train export`"
            )
    outputs = {o.name for o in session.get_outputs()}
    missing = [name for name in OUTPUTS if name not in outputs]
    if missing:
        raise ModelLoadError(f"{source}: the graph lacks output(s) {missing}; re-export it with `usv-train export`")


class OnnxModel:
    """An exported model ready to run: ``run(image_bgr, revp) -> RawOutputs``."""

    def __init__(
        self,
        path: str | Path,
        *,
        providers: Sequence[ProviderSpec] = (CPU,),
        intra_op_threads: int = 2,
        spinning: bool = False,
    ) -> None:
        self.path = Path(path)
        self.session, self.metadata = create_session(
            path, providers=providers, intra_op_threads=intra_op_threads, spinning=spinning
        )

    @property
    def input_size(self) -> tuple[int, int]:
        """(width, height) the letterbox must produce."""
        return self.metadata.input_size

    @property
    def providers(self) -> list[str]:
        return self.session.get_providers()

    def check_inputs(self, image_bgr: np.ndarray, revp: np.ndarray) -> None:
        width, height = self.input_size
        if not isinstance(image_bgr, np.ndarray) or image_bgr.dtype != np.uint8 or image_bgr.shape != (height, width, 3):
            raise ModelInputError(
                f"image: expected the letterboxed BGR image, uint8 ({height}, {width}, 3), got "
                f"{getattr(image_bgr, 'dtype', type(image_bgr).__name__)} {getattr(image_bgr, 'shape', '')}; letterbox "
                f"the camera frame to the model's {width}x{height} (letterbox_transform(frame_size, model.input_size))"
            )
        if not isinstance(revp, np.ndarray) or revp.dtype != np.float32 or revp.shape != (RADAR_CHANNELS, height, width):
            raise ModelInputError(
                f"revp: expected the REVP map, float32 ({RADAR_CHANNELS}, {height}, {width}), got "
                f"{getattr(revp, 'dtype', type(revp).__name__)} {getattr(revp, 'shape', '')}; build it with "
                f"revp_map(points, transform, model.metadata.revp, calib)"
            )

    def run(self, image_bgr: np.ndarray, revp: np.ndarray) -> RawOutputs:
        """One frame: letterboxed BGR uint8 (H, W, 3) and REVP float32 (4, H, W)."""
        self.check_inputs(image_bgr, revp)
        boxes, obj, cls, seg_map = self.session.run(
            list(OUTPUTS), {IMAGE_INPUT: image_bgr[None], RADAR_INPUT: revp[None]}
        )
        return RawOutputs(boxes[0], obj[0], cls[0], seg_map[0])


def prepare_inputs(sample: Sample, metadata: ModelMetadata) -> tuple[np.ndarray, np.ndarray]:
    """A frame's model inputs as the runtime makes them: letterboxed BGR image and REVP map."""
    transform = letterbox_transform(sample.image_size, metadata.input_size)
    image = transform.image(sample.image, metadata.letterbox_pad_value)
    points = sample.radar
    if metadata.radar_frames != 1:
        if metadata.radar_frames not in sample.radar_accumulated:
            raise ModelInputError(
                f"frame {sample.frame_id!r}: the model takes radar accumulated over {metadata.radar_frames} frames, "
                f"but the frame has {sorted(sample.radar_accumulated) or 'none'}"
            )
        points = sample.radar_accumulated[metadata.radar_frames]
    return image, revp_map(points, transform, metadata.revp, sample.calib)

"""Start-up checks, before anything is spawned: a runtime that cannot work must not start half-way.

A missing or corrupt model, a replay folder that is not there, a calibration file that does not
parse or a ``[mavlink]`` section the bridge would refuse (link URL, sector layout, signing key file)
would otherwise surface as a process crashing and being restarted forever, or as a bridge that stays
down while the rest runs; here they stop `usv-edge run` with one message that names the file, the
field and how to fix it.
"""

from __future__ import annotations

from pathlib import Path

from edge_runtime.config import BUNDLED_MODEL, RuntimeConfig
from edge_runtime.model_metadata import MetadataError, ModelMetadata

GET_A_MODEL = (
    "export one with `usv-train export --weights CKPT --out model.onnx` (or, for plumbing only, random weights: "
    "`usv-train export --untrained asy-vrnet-nano --out model.onnx`), then run `usv-edge run --model model.onnx` "
    "or set [perception] model in the configuration"
)


class StartupError(RuntimeError):
    """The runtime cannot start; the message says what to change."""


def check_model(config: RuntimeConfig, from_option: bool = False) -> ModelMetadata:
    """The model loads in onnxruntime with the configured providers and its metadata is complete.
    ``from_option``: the path came from ``--model``, so that is what the message names."""
    from edge_runtime.inference import ModelLoadError, create_session

    path = config.model_path()
    where = "--model" if from_option else f"{config.origin}: perception.model"
    if not path.is_file():
        if path == BUNDLED_MODEL:
            raise StartupError(f"no model: the bundled demo model {path} is not installed; {GET_A_MODEL}")
        raise StartupError(f"{where}: {path}: no such model file; {GET_A_MODEL}")
    try:
        session, metadata = create_session(path, providers=config.perception.providers, intra_op_threads=1)
    except (ModelLoadError, MetadataError, ValueError, OSError) as error:
        raise StartupError(f"{where}: {error}") from None
    del session
    from edge_runtime.perception.process import ModelMismatch, check_model as check_against_config

    try:  # classes, radar frames, input size pinned in [perception] must match the model's
        check_against_config(metadata, config.perception, config.origin, str(path))
    except ModelMismatch as error:
        raise StartupError(str(error)) from None
    return metadata


def check_files(config: RuntimeConfig) -> None:
    """Files and folders the configured drivers need (the signing key file: ``check_mavlink``)."""
    from edge_runtime.waterscenes.formats import FormatError, read_calib

    needed: list[tuple[str, str, bool]] = []  # (dotted field, path, is a folder)
    if config.camera.driver == "replay":
        needed.append(("camera.replay.path", config.camera.replay.path, True))
    if config.camera.driver == "mcap":
        path = Path(config.camera.mcap.path)
        if not (path.is_file() or path.is_dir()):
            raise StartupError(f"{config.origin}: camera.mcap.path: {path}: no such file or folder")
    if config.radar.driver == "radar_csv":
        needed.append(("radar.radar_csv.path", config.radar.radar_csv.path, True))
    for dotted, text, folder in needed:
        path = Path(text)
        if not (path.is_dir() if folder else path.is_file()):
            raise StartupError(f"{config.origin}: {dotted}: {path}: no such {'folder' if folder else 'file'}")
    if config.camera.calib:
        try:
            read_calib(config.camera.calib)
        except FormatError as error:
            raise StartupError(f"{config.origin}: camera.calib: {error}") from None


def check_mavlink(config: RuntimeConfig) -> None:
    """The bridge's own check of ``[mavlink]`` (link URL, sector layout, signing key), when it is enabled."""
    if not config.mavlink.enabled:
        return
    from edge_runtime.mavlink.bridge import settings_from_config

    try:
        settings_from_config(config)
    except ValueError as error:
        raise StartupError(str(error)) from None


def check_rings(config: RuntimeConfig) -> None:
    """Every stream a process reads is written under this configuration, and the rings fit in /dev/shm."""
    from edge_runtime.runtime.processes import enabled_processes
    from edge_runtime.runtime.streams import StreamError, check_streams

    try:
        check_streams(config, [spec.name for spec in enabled_processes(config)])
    except StreamError as error:
        raise StartupError(str(error)) from None


def preflight(config: RuntimeConfig, model_from_option: bool = False) -> ModelMetadata:
    check_files(config)
    check_rings(config)
    check_mavlink(config)
    return check_model(config, model_from_option)

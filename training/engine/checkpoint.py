"""Checkpoints: one typed record (``Checkpoint``) written with torch.save as plain data, the one
format training, evaluation and export read.

A checkpoint holds the model's state dict, the EMA weights (or None) and their update count, the
optimiser, scheduler, grad scaler and loss weighting states, the RNG states, ``epoch`` (epochs
completed), ``step_in_epoch`` (optimiser steps already done in the next epoch: a run stopped by
max_iters resumes mid-epoch), ``step`` (in all), ``running`` (the partial epoch's loss sums),
``metrics`` (the last validation headline), ``best_metric``, the ``ExperimentConfig`` it was
trained with (from which it rebuilds its own model), ``world_size`` (the DDP processes that
trained it) and ``version``, the format's version.

On disk everything is tensors and plain Python data, so checkpoints load with
``torch.load(weights_only=True)``: opening one never runs pickled code. Format versions:
- 0: written before the version was stored (no ``version`` key). Same keys; its config may hold
  partial ``[model.switches]`` / ``[data.augment_options]`` tables, which load over the defaults
  they were trained with (the paper's model, the default augmentation). Read as it is.
- 1: ``version`` stored; the config holds every key of every typed record.
A checkpoint of a newer version than ``CHECKPOINT_VERSION`` is refused: upgrade usv-edge.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from edge_runtime.preprocess.revp import RevpConfig
from training.engine.config import ConfigError, ExperimentConfig

CHECKPOINT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file and what is wrong."""


@dataclass
class Checkpoint:
    """Everything one moment of a run leaves behind (the module docstring says what each part is)."""

    model: dict[str, torch.Tensor]
    ema: dict[str, torch.Tensor] | None
    optimizer: dict[str, Any]
    scheduler: dict[str, Any]
    scaler: dict[str, Any]
    weighting: dict[str, Any]
    rng: dict[str, Any]
    epoch: int
    step: int
    metrics: dict[str, Any]
    best_metric: float | None
    config: ExperimentConfig
    ema_updates: int = 0
    step_in_epoch: int = 0
    running: dict[str, float] = field(default_factory=dict)
    world_size: int = 1
    version: int = CHECKPOINT_VERSION

    @classmethod
    def of_weights(cls, model: dict[str, torch.Tensor], config: ExperimentConfig, epoch: int = 0,
                   step: int = 0) -> "Checkpoint":
        """Weights without a training state (an untrained or imported model), loadable for inference."""
        return cls(model, None, {}, {}, {}, {}, {}, epoch, step, {}, None, config)

    def to_dict(self) -> dict[str, Any]:
        return {**{f.name: getattr(self, f.name) for f in dataclasses.fields(self)}, "config": self.config.to_dict()}

    @classmethod
    def from_dict(cls, data: dict[str, Any], path: str | Path) -> "Checkpoint":
        version = data.get("version", 0)
        if not isinstance(version, int) or isinstance(version, bool) or not 0 <= version <= CHECKPOINT_VERSION:
            raise CheckpointError(f"{path}: checkpoint format version {version!r}; this usv-edge reads versions 0 to "
                                  f"{CHECKPOINT_VERSION}: a newer usv-train wrote it, upgrade usv-edge to read it")
        missing = [key for key in REQUIRED_KEYS if key not in data]
        if missing:
            raise CheckpointError(f"{path}: missing {missing}; was it written by `usv-train train`?")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise CheckpointError(f"{path}: unknown key(s) {unknown} in a version {version} checkpoint")
        try:
            config = ExperimentConfig.from_dict(data["config"], source=f"{path} (config)")
        except ConfigError as error:
            raise CheckpointError(str(error)) from None
        return cls(**{**data, "config": config, "version": CHECKPOINT_VERSION})


# The fields without a default: every checkpoint, of any version, holds them.
REQUIRED_KEYS = tuple(f.name for f in dataclasses.fields(Checkpoint)
                      if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)


def save_checkpoint(path: str | Path, checkpoint: Checkpoint) -> None:
    """Write atomically (temporary file, then rename): a crash mid-write never leaves a torn last.pt."""
    path = Path(path)
    temporary = path.with_name(f".{path.name}.tmp")
    torch.save(checkpoint.to_dict(), temporary)
    os.replace(temporary, path)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """The checkpoint, checked for its format's keys and its config loaded (strictly)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file (a run writes DIR/last.pt and DIR/best.pt)")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # torch raises many types for a torn or foreign file
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({type(error).__name__}: {error})") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: holds a {type(data).__name__}, expected a usv-train checkpoint dict")
    return Checkpoint.from_dict(data, path)


@dataclass(frozen=True)
class CheckpointInfo:
    """What inference and evaluation need to feed a checkpoint's model as it was trained."""

    model_name: str
    input_size: tuple[int, int]  # (width, height)
    radar_frames: int
    revp: RevpConfig
    num_classes: int
    num_seg_classes: int
    metrics: dict[str, Any]
    config: dict[str, Any]  # ExperimentConfig.to_dict()
    epoch: int
    step: int
    best_metric: float | None
    weights: str  # "ema" or "model": which weights were loaded

    @property
    def experiment(self) -> ExperimentConfig:
        return ExperimentConfig.from_dict(self.config)


def build_model_from_config(config: ExperimentConfig) -> nn.Module:
    from training.model import build_model

    return build_model(config.model.name, config.model.num_classes, config.model.num_seg_classes,
                       **dataclasses.asdict(config.model.switches))


def load_for_inference(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[nn.Module, CheckpointInfo]:
    """The model rebuilt from the checkpoint's own config, with its EMA weights when it has them
    (else the raw weights), in eval mode on ``map_location``."""
    checkpoint = load_checkpoint(path, map_location)
    config = checkpoint.config
    model = build_model_from_config(config)
    weights = "ema" if checkpoint.ema is not None else "model"
    try:
        model.load_state_dict(getattr(checkpoint, weights))
    except RuntimeError as error:
        raise CheckpointError(
            f"{path}: the {weights} weights do not fit the model its config describes "
            f"({config.model.name}, {config.model.switches}): {error}"
        ) from None
    model.to(map_location).eval()
    info = CheckpointInfo(
        model_name=config.model.name,
        input_size=config.data.input_size,
        radar_frames=config.data.radar_frames,
        revp=config.data.revp,
        num_classes=config.model.num_classes,
        num_seg_classes=config.model.num_seg_classes,
        metrics=dict(checkpoint.metrics),
        config=config.to_dict(),
        epoch=checkpoint.epoch,
        step=checkpoint.step,
        best_metric=checkpoint.best_metric,
        weights=weights,
    )
    return model, info


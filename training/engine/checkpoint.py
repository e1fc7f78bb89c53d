"""Checkpoints: one dict written with torch.save, the one format training, evaluation and export read.

Keys: ``model`` (state dict), ``ema`` (averaged state dict or None), ``ema_updates``, ``optimizer``,
``scheduler``, ``scaler``, ``weighting`` (the loss weighting's state dict), ``rng``, ``epoch``
(epochs completed), ``step_in_epoch`` (optimiser steps already done in the next epoch: a run
stopped by max_iters resumes mid-epoch), ``step`` (optimiser steps in all), ``running`` (the
partial epoch's loss sums), ``metrics`` (the last validation headline), ``best_metric``, and
``config`` (``ExperimentConfig.to_dict()``), from which a checkpoint rebuilds its own model, and
``world_size`` (the number of DDP processes that trained it).

Everything inside is tensors and plain Python data, so checkpoints load with
``torch.load(weights_only=True)``: opening one never runs pickled code.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from edge_runtime.preprocess.revp import RevpConfig
from training.engine.config import ConfigError, ExperimentConfig

REQUIRED_KEYS = ("model", "ema", "optimizer", "scheduler", "scaler", "weighting", "rng", "epoch", "step", "metrics",
                 "best_metric", "config")


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file and what is wrong."""


def save_checkpoint(path: str | Path, checkpoint: dict[str, Any]) -> None:
    """Write atomically (temporary file, then rename): a crash mid-write never leaves a torn last.pt."""
    missing = [key for key in REQUIRED_KEYS if key not in checkpoint]
    if missing:
        raise CheckpointError(f"{path}: refusing to write a checkpoint without {missing}")
    path = Path(path)
    temporary = path.with_name(f".{path.name}.tmp")
    torch.save(checkpoint, temporary)
    os.replace(temporary, path)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The checkpoint dict, checked for the contract's keys."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file (a run writes DIR/last.pt and DIR/best.pt)")
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # torch raises many types for a torn or foreign file
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({type(error).__name__}: {error})") from None
    if not isinstance(checkpoint, dict):
        raise CheckpointError(f"{path}: holds a {type(checkpoint).__name__}, expected a usv-train checkpoint dict")
    missing = [key for key in REQUIRED_KEYS if key not in checkpoint]
    if missing:
        raise CheckpointError(f"{path}: missing {missing}; was it written by `usv-train train`?")
    return checkpoint


def checkpoint_config(checkpoint: dict[str, Any], path: str | Path) -> ExperimentConfig:
    try:
        return ExperimentConfig.from_dict(checkpoint["config"], source=f"{path} (config)")
    except ConfigError as error:
        raise CheckpointError(str(error)) from None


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

    return build_model(config.model.name, config.model.num_classes, config.model.num_seg_classes, **config.model.switches)


def load_for_inference(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[nn.Module, CheckpointInfo]:
    """The model rebuilt from the checkpoint's own config, with its EMA weights when it has them
    (else the raw weights), in eval mode on ``map_location``."""
    checkpoint = load_checkpoint(path, map_location)
    config = checkpoint_config(checkpoint, path)
    model = build_model_from_config(config)
    weights = "ema" if checkpoint["ema"] is not None else "model"
    try:
        model.load_state_dict(checkpoint[weights])
    except RuntimeError as error:
        raise CheckpointError(
            f"{path}: the {weights} weights do not fit the model its config describes "
            f"({config.model.name}, switches {config.model.switches}): {error}"
        ) from None
    model.to(map_location).eval()
    try:
        revp = RevpConfig.from_dict(config.data.revp)  # the trainer stores every key
    except ValueError as error:
        raise CheckpointError(f"{path}: config [data] revp: {error}") from None
    info = CheckpointInfo(
        model_name=config.model.name,
        input_size=config.data.input_size,
        radar_frames=config.data.radar_frames,
        revp=revp,
        num_classes=config.model.num_classes,
        num_seg_classes=config.model.num_seg_classes,
        metrics=dict(checkpoint["metrics"]),
        config=checkpoint["config"],
        epoch=int(checkpoint["epoch"]),
        step=int(checkpoint["step"]),
        best_metric=checkpoint["best_metric"],
        weights=weights,
    )
    return model, info


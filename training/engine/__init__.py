"""Training ASY-VRNet: config, trainer, EMA, optimiser and schedule, checkpoints, logs, DDP.

`Trainer`, `train`, `load_for_inference` and `CheckpointInfo` load torch on first use, so the
CLI (which imports this package) stays fast.
"""

from __future__ import annotations

from typing import Any

from training.engine.config import ConfigError, ExperimentConfig, load_config

__all__ = ["CheckpointInfo", "ConfigError", "ExperimentConfig", "Trainer", "load_config", "load_for_inference", "train"]
_LAZY = {"Trainer": "trainer", "train": "trainer", "load_for_inference": "checkpoint", "CheckpointInfo": "checkpoint"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from importlib import import_module

        return getattr(import_module(f"training.engine.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

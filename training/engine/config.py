"""The experiment config: typed sections loaded from a TOML file, then command-line overrides.

A config is plain data end to end: the TOML file, ``ExperimentConfig.to_dict()`` (stored in every
checkpoint, so a checkpoint rebuilds its own model) and ``ExperimentConfig.from_dict()`` are the
same nested tables. Loading goes through the runtime's engine (``edge_runtime.config.build_typed``):
an unknown section or key (with a did-you-mean), or a value of the wrong type, is an error naming
the file and the dotted key, because a misspelt key silently left at its default trains a
different model than the one asked for. ``[model.switches]``, ``[data.augment_options]`` and
``[data.revp]`` are typed records (``ModelSwitches``, ``AugmentConfig``, ``RevpConfig``): a file
states only the keys it changes. Sizes are (width, height) as everywhere in Python; the command
line writes them HxW.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edge_runtime.config import ConfigError, as_tables, build_typed
from edge_runtime.model_metadata import json_form
from edge_runtime.preprocess.revp import RevpConfig
from training.data.augment import AugmentConfig
from training.model.config import MODEL_NAMES, ModelSwitches, model_config

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
PRECISIONS = ("auto", "fp32", "fp16", "bf16")
DEVICES = ("auto", "cpu", "cuda")
RADAR_FRAME_CHOICES = (1, 3, 5)
WEIGHTINGS = ("uncertainty", "manual", "gradnorm", "mgda")
OPTIMIZERS = ("sgd", "adamw")
HEADLINE_METRICS = ("map50_95", "map50", "ar50_95", "object_miou", "drivable_miou")


@dataclass(frozen=True)
class ModelSection:
    name: str = "asy-vrnet-nano"
    num_classes: int = 7
    num_seg_classes: int = 9
    switches: ModelSwitches = field(default_factory=ModelSwitches)  # build_model's switches; defaults: the paper's model


@dataclass(frozen=True)
class DataSection:
    input_size: tuple[int, int] = (320, 320)  # (width, height), multiples of 32
    radar_frames: int = 1
    train_split: str = "train"
    val_split: str = "val"
    workers: int = 4
    augment: bool = True
    augment_options: AugmentConfig = field(default_factory=AugmentConfig)
    revp: RevpConfig = field(default_factory=RevpConfig)  # every key stored: a checkpoint never depends on defaults


@dataclass(frozen=True)
class TrainSection:
    epochs: int = 100
    batch: int = 16  # global batch: split evenly over the DDP processes
    max_iters: int = 0  # stop after this many optimiser steps in all (0: run every epoch)
    seed: int = 0
    device: str = "auto"
    precision: str = "auto"  # auto: fp16 mixed precision on CUDA, fp32 on CPU
    grad_clip: float = 10.0  # max gradient norm; 0 disables clipping
    val_every: int = 1  # validate every k epochs (and at the end); 0 disables validation
    best_metric: tuple[str, ...] = ("map50_95", "drivable_miou")  # best.pt maximises their mean
    deterministic: bool = False  # deterministic algorithms (exact resume); slower on CUDA
    progress: bool = True


@dataclass(frozen=True)
class OptimSection:
    name: str = "sgd"  # sgd (the paper's, nesterov) or adamw (betas (momentum, 0.999), decoupled decay)
    lr: float = 1e-2  # at lr_reference_batch; scaled linearly with the batch
    lr_reference_batch: int = 64
    min_lr_ratio: float = 0.01  # cosine ends at lr * min_lr_ratio (1e-4 for the paper)
    warmup_epochs: float = 3.0
    momentum: float = 0.937
    nesterov: bool = True
    weight_decay: float = 5e-4  # on conv / linear weights only


@dataclass(frozen=True)
class EmaSection:
    enabled: bool = True
    decay: float = 0.9999
    tau: float = 2000.0  # ramp: decay * (1 - exp(-updates / tau))


@dataclass(frozen=True)
class LossSection:
    weighting: str = "uncertainty"
    manual_weights: dict[str, float] = field(default_factory=lambda: {"box": 1.0, "obj": 2.0, "cls": 2.0, "seg": 5.0})
    gradnorm_alpha: float = 1.5
    box_loss: str = "iou"
    l1_last_epochs: int = 15  # the YOLOX L1 box term is on for the last N epochs


SECTIONS: dict[str, type] = {
    "model": ModelSection,
    "data": DataSection,
    "train": TrainSection,
    "optim": OptimSection,
    "ema": EmaSection,
    "loss": LossSection,
}


@dataclass(frozen=True)
class ExperimentConfig:
    model: ModelSection = ModelSection()
    data: DataSection = DataSection()
    train: TrainSection = TrainSection()
    optim: OptimSection = OptimSection()
    ema: EmaSection = EmaSection()
    loss: LossSection = LossSection()

    def __post_init__(self) -> None:
        check(self)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain nested data (lists for tuples, values for enums): TOML-, JSON- and torch.save-safe."""
        return as_tables(self)

    @classmethod
    def from_dict(cls, tables: dict[str, Any], source: str = "config") -> "ExperimentConfig":
        """Strict: unknown sections and keys and mistyped values raise ConfigError naming ``source``."""
        return build_typed(cls, tables, source)

    def replace(self, section: str, **values: Any) -> "ExperimentConfig":
        """A copy with some keys of one section changed (and checked)."""
        tables = self.to_dict()
        tables[section].update({key: as_tables(value) if dataclasses.is_dataclass(value) else json_form(value)
                                for key, value in values.items()})
        return ExperimentConfig.from_dict(tables, source="override")


def check(config: ExperimentConfig) -> None:
    """Value checks across fields, each naming the key and a valid choice."""
    model, data, train, optim, ema, loss = (config.model, config.data, config.train, config.optim, config.ema, config.loss)
    problems = []
    if model.name not in MODEL_NAMES:
        problems.append(f"[model] name = {model.name!r}: choose one of {', '.join(MODEL_NAMES)}")
    if model.num_classes < 1 or model.num_seg_classes < 2:
        problems.append("[model] num_classes must be >= 1 and num_seg_classes >= 2")
    width, height = data.input_size
    if width <= 0 or height <= 0 or width % 32 or height % 32:
        problems.append(f"[data] input_size = {list(data.input_size)}: [width, height] must be positive multiples of 32")
    if data.radar_frames not in RADAR_FRAME_CHOICES:
        problems.append(f"[data] radar_frames = {data.radar_frames}: choose one of {RADAR_FRAME_CHOICES}")
    try:
        model_config(model.name, model.num_classes, model.num_seg_classes, **dataclasses.asdict(model.switches))
    except (TypeError, ValueError) as error:
        problems.append(f"[model] switches: {error}")
    if data.workers < 0:
        problems.append(f"[data] workers = {data.workers}: must be >= 0 (0 loads in the main process)")
    if train.epochs < 1 or train.batch < 1 or train.max_iters < 0 or train.val_every < 0 or train.seed < 0:
        problems.append("[train] epochs and batch must be >= 1; max_iters, val_every and seed >= 0")
    if train.device not in DEVICES:
        problems.append(f"[train] device = {train.device!r}: choose one of {', '.join(DEVICES)}")
    if train.precision not in PRECISIONS:
        problems.append(f"[train] precision = {train.precision!r}: choose one of {', '.join(PRECISIONS)}")
    if not (math.isfinite(train.grad_clip) and train.grad_clip >= 0):
        problems.append(f"[train] grad_clip = {train.grad_clip}: must be >= 0 (0 disables clipping)")
    bad_metrics = [m for m in train.best_metric if m not in HEADLINE_METRICS]
    if bad_metrics or not train.best_metric:
        problems.append(f"[train] best_metric = {list(train.best_metric)}: use names of {', '.join(HEADLINE_METRICS)}")
    if not optim.lr > 0 or optim.lr_reference_batch < 1 or not 0 < optim.min_lr_ratio <= 1:
        problems.append("[optim] lr must be > 0, lr_reference_batch >= 1 and 0 < min_lr_ratio <= 1")
    if optim.name not in OPTIMIZERS:
        problems.append(f"[optim] name = {optim.name!r}: choose one of {', '.join(OPTIMIZERS)}")
    if optim.warmup_epochs < 0 or not 0 <= optim.momentum < 1 or optim.weight_decay < 0:
        problems.append("[optim] warmup_epochs and weight_decay must be >= 0 and 0 <= momentum < 1")
    if not 0 < ema.decay < 1 or not ema.tau > 0:
        problems.append(f"[ema] decay = {ema.decay}, tau = {ema.tau}: need 0 < decay < 1 and tau > 0")
    if loss.weighting not in WEIGHTINGS:
        problems.append(f"[loss] weighting = {loss.weighting!r}: choose one of {', '.join(WEIGHTINGS)}")
    if loss.box_loss not in ("iou", "giou"):
        problems.append(f"[loss] box_loss = {loss.box_loss!r}: choose 'iou' or 'giou'")
    if loss.l1_last_epochs < 0:
        problems.append(f"[loss] l1_last_epochs = {loss.l1_last_epochs}: must be >= 0")
    if problems:
        raise ConfigError("; ".join(problems))


def resolve_config_path(name_or_path: str | Path) -> Path:
    """A path to a TOML file, or the name of a bundled config (``paper``, ``cpu-small``)."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    bundled = CONFIG_DIR / f"{name_or_path}.toml"
    if bundled.is_file():
        return bundled
    available = ", ".join(sorted(p.stem for p in CONFIG_DIR.glob("*.toml")))
    raise ConfigError(f"config {str(name_or_path)!r} is neither a file nor a bundled config ({available})")


def load_config(name_or_path: str | Path) -> ExperimentConfig:
    """Read a TOML experiment config (a path or a bundled name); errors name the file and line or key."""
    path = resolve_config_path(name_or_path)
    try:
        tables = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: not valid TOML: {error}") from None
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path}: cannot read: {error}") from None
    return ExperimentConfig.from_dict(tables, source=str(path))


def parse_assignment(text: str) -> tuple[str, str, Any]:
    """``SECTION.KEY=VALUE`` with a TOML value (``train.grad_clip=5``, ``model.name="asy-vrnet-s"``);
    a bare word that is not TOML is taken as a string (``train.device=cpu``)."""
    target, sep, raw = text.partition("=")
    section, dot, key = target.strip().partition(".")
    if not sep or not dot or not key or section not in SECTIONS:
        raise ConfigError(
            f"--set {text!r}: write SECTION.KEY=VALUE with SECTION one of {', '.join(SECTIONS)}, e.g. train.grad_clip=5"
        )
    try:
        value = tomllib.loads(f"value = {raw.strip()}")["value"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return section, key.strip(), value


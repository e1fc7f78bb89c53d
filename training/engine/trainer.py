"""The training loop of ASY-VRNet (the recipe: docs/reference.md, "Training").

One optimiser step: normalise the uint8 images (``normalize_images``, the one normalisation),
forward under autocast, the four sub-task losses {box, obj, cls, seg} in float32, the multi-task
weighting into one total, backward through the GradScaler, gradient clipping, the optimiser step
(SGD, or AdamW), the per-step learning rate, the EMA update.

Exact resume. Everything a step depends on is in the checkpoint (weights, EMA, optimiser
momentum, schedule step, scaler, loss weighting, RNG), and the data order and augmentation of an
epoch are functions of (seed, epoch) alone (``build_loader``), so a run stopped after k steps and
resumed takes the same steps as one that never stopped; mid-epoch, the resumed epoch skips the
batches it already took.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterator, Sequence
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn
from tqdm import tqdm

from training.engine.checkpoint import (
    Checkpoint,
    CheckpointError,
    build_model_from_config,
    load_checkpoint,
    save_checkpoint,
)
from training.engine.config import ConfigError, ExperimentConfig
from training.engine.distributed import (
    all_reduce_sum,
    average_gradients,
    barrier,
    check_replicas_agree,
    cleanup_distributed,
    setup_distributed,
    unwrap_model,
    wrap_model,
)
from training.engine.ema import ModelEMA
from training.engine.logging import MetricsLog
from training.engine.optim import WarmupCosineSchedule, build_optimizer

LAST_CHECKPOINT = "last.pt"
BEST_CHECKPOINT = "best.pt"
CONFIG_RECORD = "config.json"
# Keys a resumed run may change: how long and where it runs, not what it computes per step.
RESUMABLE_CHANGES = {
    ("train", "epochs"), ("train", "max_iters"), ("train", "device"), ("train", "val_every"),
    ("train", "progress"), ("train", "best_metric"), ("data", "workers"), ("data", "val_split"),
}
LOSS_TERMS = ("total", "box", "obj", "cls", "seg", "l1")
# tqdm's bar without its own remaining time (that of the epoch, which disagreed with the run's ETA)
EPOCH_BAR = "{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}, {rate_fmt}{postfix}]"


class NonFiniteLossError(RuntimeError):
    """The loss became NaN or infinite: training has diverged or a batch holds bad targets."""


@dataclass
class TrainResult:
    run_dir: Path
    last_checkpoint: Path
    best_checkpoint: Path | None
    steps: int
    epochs_completed: int
    best_metric: float | None
    stopped_by_max_iters: bool


def resolve_device(requested: str) -> torch.device:
    if requested == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if requested == "cuda" and not torch.cuda.is_available():
        raise ConfigError("[train] device = 'cuda' but torch sees no CUDA device; use --device cpu")
    return torch.device(requested)


def resolve_precision(requested: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype (None: plain float32)."""
    if requested == "auto":
        return torch.float16 if device.type == "cuda" else None
    if requested == "fp16" and device.type != "cuda":
        raise ConfigError("[train] precision = 'fp16' needs CUDA; on CPU use 'bf16' or 'fp32'")
    if requested == "bf16" and device.type == "cuda" and not torch.cuda.is_bf16_supported():
        raise ConfigError("[train] precision = 'bf16': this GPU has no bfloat16; use 'fp16' or 'fp32'")
    return {"fp32": None, "fp16": torch.float16, "bf16": torch.bfloat16}[requested]


def shared_parameters(model: nn.Module) -> list[nn.Parameter]:
    """The last layer all four sub-tasks share, for GradNorm / MGDA's per-task gradients: the last
    fusion pair (its image output feeds segmentation, its radar output detection), or the last
    image stage of a camera-only model. The last shared layer keeps the extra backward passes short."""
    backbone = unwrap_model(model).backbone
    shared = backbone.fusion[-1] if len(backbone.fusion) else backbone.image_branch.stages[-1]
    return list(shared.parameters())


def config_differences(old: ExperimentConfig, new: ExperimentConfig) -> list[str]:
    """Changes between a checkpoint's config and a resumed run's that would alter its steps."""
    differences = []
    old_tables, new_tables = old.to_dict(), new.to_dict()
    for section, table in old_tables.items():
        for key, value in table.items():
            if (section, key) not in RESUMABLE_CHANGES and new_tables[section][key] != value:
                differences.append(f"[{section}] {key}: {value!r} in the checkpoint, {new_tables[section][key]!r} now")
    return differences


def capture_rng() -> dict[str, Any]:
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def restore_rng(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])


def set_determinism(deterministic: bool, device: torch.device) -> None:
    if deterministic:
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # cuBLAS needs it for repeatable sums
    torch.use_deterministic_algorithms(deterministic)
    torch.backends.cudnn.deterministic = deterministic
    torch.backends.cudnn.benchmark = device.type == "cuda" and not deterministic


def score_of(headline: dict[str, float], names: Sequence[str]) -> float | None:
    """Mean of the named headline metrics that are defined (NaN = nothing to measure)."""
    values = [headline[name] for name in names if headline.get(name) is not None and math.isfinite(headline[name])]
    return sum(values) / len(values) if values else None


class Trainer:
    """Builds everything a run needs from the config, then ``fit()``; ``train_step`` is one step."""

    def __init__(
        self, config: ExperimentConfig, data_root: str | Path, run_dir: str | Path, *, resume: str | Path | None = None
    ) -> None:
        self.device = resolve_device(config.train.device)
        self.autocast_dtype = resolve_precision(config.train.precision, self.device)
        self.config = config
        self.run_dir = Path(run_dir)
        self.context = setup_distributed(self.device.type)
        if self.context.enabled and self.device.type == "cuda":
            self.device = torch.device("cuda", self.context.local_rank)
        if config.train.batch % self.context.world_size:
            raise ConfigError(
                f"[train] batch = {config.train.batch} does not split over {self.context.world_size} processes; "
                "use a multiple of --nproc_per_node"
            )
        checkpoint = self._checkpoint_to_resume(resume)
        set_determinism(config.train.deterministic, self.device)
        self._build_data(data_root)
        self._build_model()

        self.epoch, self.step_in_epoch, self.step = 0, 0, 0
        self.running: dict[str, float] = {}
        self.best_metric: float | None = None
        self.metrics: dict[str, Any] = {}
        if checkpoint is not None:
            self._restore(checkpoint)
        if self.context.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            (self.run_dir / CONFIG_RECORD).write_text(json.dumps(config.to_dict(), indent=2), encoding="utf-8")
            self.log = MetricsLog(self.run_dir, keep_epochs=self.epoch)

    def _checkpoint_to_resume(self, resume: str | Path | None) -> Checkpoint | None:
        """The checkpoint to continue, if its recipe matches; a fresh run never overwrites a run."""
        if resume is None:
            if (self.run_dir / LAST_CHECKPOINT).exists():
                raise ConfigError(
                    f"{self.run_dir} already holds a run ({LAST_CHECKPOINT}); pass --resume "
                    f"{self.run_dir / LAST_CHECKPOINT} to continue it, or choose another --out"
                )
            return None
        checkpoint = load_checkpoint(resume, "cpu")
        differences = config_differences(checkpoint.config, self.config)
        if differences:
            raise CheckpointError(
                f"{resume}: resuming would change how the run trains ({'; '.join(differences)}); "
                "resume with the checkpoint's settings, or start a new run in another --out"
            )
        return checkpoint

    def _build_data(self, data_root: str | Path) -> None:
        from training.data import WaterScenesDataset, build_loader

        data, train = self.config.data, self.config.train
        augment = data.augment_options if data.augment else None
        self.train_set = WaterScenesDataset(
            data_root, data.train_split, data.input_size, data.radar_frames, data.revp, augment, train.seed
        )
        batch = train.batch // self.context.world_size
        pin = self.device.type == "cuda"
        self.train_loader = build_loader(
            self.train_set, batch, shuffle=True, workers=data.workers, seed=train.seed,
            distributed=self.context.enabled, pin_memory=pin,
        )
        self.iters_per_epoch = len(self.train_loader)
        self.val_loader = None
        if train.val_every and self.context.is_main:
            try:
                val_set = WaterScenesDataset(
                    data_root, data.val_split, data.input_size, data.radar_frames, data.revp, None, train.seed
                )
            except ValueError as error:
                raise ConfigError(f"validation split: {error}; or train without validation: --val-every 0") from None
            self.val_loader = build_loader(
                val_set, batch, shuffle=False, workers=data.workers, seed=train.seed, pin_memory=pin
            )

    def _build_model(self) -> None:
        """Model, EMA, DDP wrapper, losses, weighting, optimiser, schedule and scaler."""
        from training.losses import YoloxLoss, build_weighting

        config = self.config
        torch.manual_seed(config.train.seed)  # the same initial weights on every process
        model = build_model_from_config(config).to(self.device)
        self.ema = ModelEMA(model, config.ema.decay, config.ema.tau) if config.ema.enabled else None
        self.model = wrap_model(model, self.context, self.device)
        self.detection_loss = YoloxLoss(config.model.num_classes, model.strides, box_loss=config.loss.box_loss)
        weighting_options: dict[str, Any] = {
            "manual": {"weights": config.loss.manual_weights},
            "gradnorm": {"alpha": config.loss.gradnorm_alpha},
        }.get(config.loss.weighting, {})
        self.weighting = build_weighting(config.loss.weighting, **weighting_options).to(self.device)
        self.shared = shared_parameters(model) if config.loss.weighting in ("gradnorm", "mgda") else None
        self.optimizer = build_optimizer(model, self.weighting.parameters(), config.optim, config.train.batch)
        self.schedule = WarmupCosineSchedule(
            self.optimizer,
            round(config.optim.warmup_epochs * self.iters_per_epoch),
            config.train.epochs * self.iters_per_epoch,
            config.optim.min_lr_ratio,
        )
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=self.autocast_dtype == torch.float16)

    # ---- state -------------------------------------------------------------------------------
    def _restore(self, checkpoint: Checkpoint) -> None:
        unwrap_model(self.model).load_state_dict(checkpoint.model)
        if self.ema is not None:  # the configs match, so the checkpoint has EMA weights too
            self.ema.load_state_dict(checkpoint.ema, checkpoint.ema_updates)
        self.optimizer.load_state_dict(checkpoint.optimizer)
        self.schedule.load_state_dict(checkpoint.scheduler)
        self.scaler.load_state_dict(checkpoint.scaler)
        self.weighting.load_state_dict(checkpoint.weighting)
        restore_rng(checkpoint.rng)
        self.epoch = checkpoint.epoch
        self.step_in_epoch = checkpoint.step_in_epoch
        self.step = checkpoint.step
        self.running = dict(checkpoint.running)
        self.best_metric = checkpoint.best_metric
        self.metrics = dict(checkpoint.metrics)

    def state(self) -> Checkpoint:
        """The checkpoint of the current moment."""
        return Checkpoint(
            model=unwrap_model(self.model).state_dict(),
            ema=self.ema.state_dict() if self.ema is not None else None,
            ema_updates=self.ema.updates if self.ema is not None else 0,
            optimizer=self.optimizer.state_dict(),
            scheduler=self.schedule.state_dict(),
            scaler=self.scaler.state_dict(),
            weighting=self.weighting.state_dict(),
            rng=capture_rng(),
            epoch=self.epoch,
            step_in_epoch=self.step_in_epoch,
            step=self.step,
            running=dict(self.running),
            metrics=dict(self.metrics),
            best_metric=self.best_metric,
            config=self.config,
            world_size=self.context.world_size,
        )

    # ---- one step ----------------------------------------------------------------------------
    def train_step(self, batch: Any) -> dict[str, float]:
        """One optimiser step on a collated ``Batch``; returns the unweighted loss terms, the weighted
        ``total``, ``num_fg``, the gradient norm before clipping and ``skipped`` (fp16 overflow)."""
        from training.data.normalize import normalize_images
        from training.losses import segmentation_loss

        self.model.train()
        batch = batch.to(self.device)
        images = normalize_images(batch.images)
        autocast = (
            torch.autocast(self.device.type, dtype=self.autocast_dtype) if self.autocast_dtype else nullcontext()
        )
        with autocast:
            output = self.model(images, batch.radar)
        detection = self.detection_loss(output.detection, batch.boxes, batch.classes)
        losses = {**detection.subtasks(), "seg": segmentation_loss(output.segmentation, batch.segmentation)}
        total = self.weighting(losses, self.shared)
        if not torch.isfinite(total):
            terms = ", ".join(f"{name}={float(value.detach()):.4g}" for name, value in losses.items())
            raise NonFiniteLossError(
                f"step {self.step + 1} (epoch {self.epoch + 1}): the loss is {float(total.detach())} ({terms}) on frames "
                f"{list(batch.frame_ids)}; lower [optim] lr, set [train] precision = 'fp32', or check these "
                "frames with `usv-train dataset check`"
            )
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(total).backward()
        average_gradients(self.weighting.parameters(), self.context)
        self.scaler.unscale_(self.optimizer)
        parameters = [p for p in self.model.parameters() if p.grad is not None]
        clip = self.config.train.grad_clip
        grad_norm = torch.nn.utils.clip_grad_norm_(parameters, clip if clip > 0 else math.inf)
        scale = self.scaler.get_scale()
        self.scaler.step(self.optimizer)
        self.scaler.update()
        skipped = self.scaler.is_enabled() and self.scaler.get_scale() < scale  # inf gradients: step skipped
        self.schedule.step()
        if self.ema is not None:
            self.ema.update(unwrap_model(self.model))
        self.step += 1
        self.step_in_epoch += 1
        result = {name: float(value.detach()) for name, value in losses.items()}
        result.update(total=float(total.detach()), l1=float(detection.l1.detach()), num_fg=float(detection.num_fg),
                      grad_norm=float(grad_norm), skipped=float(skipped))
        return result

    # ---- the run -----------------------------------------------------------------------------
    def _epoch_batches(self) -> Iterator[Any]:
        """This epoch's batches in their (seed, epoch) order, without those a resumed run already took
        (loaded and dropped: resuming mid-epoch costs the loading of the batches it skips)."""
        for holder in (self.train_loader.sampler, self.train_loader.batch_sampler, self.train_set):
            if hasattr(holder, "set_epoch"):
                holder.set_epoch(self.epoch)
        iterator = iter(self.train_loader)
        for _ in range(self.step_in_epoch):
            next(iterator)
        return iterator

    def _target_steps(self) -> int:
        total = self.config.train.epochs * self.iters_per_epoch
        return min(total, self.config.train.max_iters) if self.config.train.max_iters else total

    def _accumulate(self, result: dict[str, float]) -> None:
        for key, value in result.items():
            self.running[key] = self.running.get(key, 0.0) + value
        self.running["count"] = self.running.get("count", 0.0) + 1

    def _epoch_means(self) -> dict[str, float]:
        """The epoch's mean loss terms over every process's steps."""
        keys = sorted(k for k in self.running if k != "count")
        values = [self.running[k] for k in keys] + [self.running.get("count", 0.0)]
        sums = torch.tensor(values, dtype=torch.float64, device=self.device)  # NCCL reduces on the GPU
        all_reduce_sum(sums, self.context)
        count = max(float(sums[-1]), 1.0)
        means = {key: float(value) / count for key, value in zip(keys, sums[:-1].tolist())}
        means["skipped"] = float(sums[keys.index("skipped")]) if "skipped" in keys else 0.0
        return means

    def _validate(self) -> dict[str, float]:
        from training.evaluation import evaluate

        model = self.ema.module if self.ema is not None else unwrap_model(self.model)
        report = evaluate(model, self.val_loader, device=self.device, progress=self.config.train.progress)
        return report.headline()

    def _end_epoch(self, partial: bool, final: bool, epoch_seconds: float) -> dict[str, Any]:
        """Log the epoch, validate when due (every val_every epochs and at the end of the run),
        write last.pt and, when the score improved, best.pt (main process only)."""
        train = self.config.train
        check_replicas_agree(
            [*unwrap_model(self.model).parameters(), *self.weighting.parameters()], self.context, "weights"
        )
        means = self._epoch_means()
        epoch_number = self.epoch + (0 if partial else 1)
        row: dict[str, Any] = {"epoch": self.epoch + 1, "epochs_done": round(self.step / self.iters_per_epoch, 4),
                               "step": self.step, "partial": partial, "time_s": round(epoch_seconds, 3),
                               "lr": self.schedule.last_lr()}
        terms = LOSS_TERMS if self.detection_loss.use_l1 else tuple(t for t in LOSS_TERMS if t != "l1")
        row.update({f"loss/{name}": means[name] for name in terms})
        row.update(grad_norm=means.get("grad_norm"), num_fg=means.get("num_fg"), skipped_steps=int(means["skipped"]))
        row.update({f"weight/{task}": value for task, value in self.weighting.weights().items()})
        if hasattr(self.weighting, "log_variances"):
            row.update({f"log_var/{task}": value for task, value in self.weighting.log_variances().items()})
        if not partial:
            self.epoch, self.step_in_epoch, self.running = epoch_number, 0, {}
        due = train.val_every and (epoch_number % train.val_every == 0 or final)
        improved = False
        if self.context.is_main and due:
            self.metrics = self._validate()
            row.update({f"val/{name}": value for name, value in self.metrics.items()})
            score = score_of(self.metrics, train.best_metric)
            row["score"] = score
            improved = score is not None and (self.best_metric is None or score > self.best_metric)
            if improved:
                self.best_metric = score
        if self.context.is_main:
            state = self.state()
            save_checkpoint(self.run_dir / LAST_CHECKPOINT, state)
            if improved:
                save_checkpoint(self.run_dir / BEST_CHECKPOINT, state)
            row["best_metric"] = self.best_metric
            self.log.append(row)
            self.log.plot()
        barrier(self.context)
        return row

    def fit(self) -> TrainResult:
        """Train to the configured epochs or max_iters; returns where everything was written."""
        train = self.config.train
        target = self._target_steps()
        started, started_step = time.perf_counter(), self.step
        try:
            while self.epoch < train.epochs and self.step < target:
                self.detection_loss.use_l1 = self.epoch >= train.epochs - self.config.loss.l1_last_epochs
                epoch_started = time.perf_counter()
                bar = tqdm(total=self.iters_per_epoch, initial=self.step_in_epoch, unit="step",
                           desc=f"epoch {self.epoch + 1}/{train.epochs}", bar_format=EPOCH_BAR,
                           disable=not (train.progress and self.context.is_main))
                with bar:
                    for batch in self._epoch_batches():
                        result = self.train_step(batch)
                        self._accumulate(result)
                        rate = (time.perf_counter() - started) / max(self.step - started_step, 1)
                        bar.set_postfix_str(self._postfix(result, rate * (target - self.step)))
                        bar.update()
                        if self.step >= target:
                            break
                partial = self.step_in_epoch < self.iters_per_epoch  # stopped by max_iters mid-epoch
                self._end_epoch(partial, self.step >= target, time.perf_counter() - epoch_started)
        finally:
            cleanup_distributed(self.context)
        best = self.run_dir / BEST_CHECKPOINT
        return TrainResult(
            run_dir=self.run_dir,
            last_checkpoint=self.run_dir / LAST_CHECKPOINT,
            best_checkpoint=best if best.is_file() else None,
            steps=self.step,
            epochs_completed=self.epoch,
            best_metric=self.best_metric,
            stopped_by_max_iters=self.step < train.epochs * self.iters_per_epoch,
        )

    @staticmethod
    def _postfix(result: dict[str, float], eta_seconds: float) -> str:
        """The losses and the one ETA: the whole run's remaining steps at the run's mean time per step
        so far (validation included), not tqdm's own for the epoch."""
        terms = " ".join(f"{name} {result[name]:.3f}" for name in LOSS_TERMS if name in result)
        hours, rest = divmod(int(eta_seconds), 3600)
        return f"{terms} | run eta {hours}:{rest // 60:02d}:{rest % 60:02d}"


def train(
    config: ExperimentConfig, data_root: str | Path, run_dir: str | Path, *, resume: str | Path | None = None
) -> TrainResult:
    """Build a Trainer and run it."""
    return Trainer(config, data_root, run_dir, resume=resume).fit()


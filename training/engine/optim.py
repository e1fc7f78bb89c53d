"""The optimiser with the recipe's parameter groups, and the per-step cosine learning rate with
linear warm-up.

SGD with nesterov momentum is the paper's. AdamW is the alternative for short schedules: it moves
every parameter by about the learning rate whatever its gradient's scale, so the clustering blocks'
layer scales, which start at 1e-5 and grow only by the size of their gradients under SGD, can switch
on within a few thousand steps (docs/results.md).

Weight decay pulls parameters towards 0. That is right for conv and linear kernels, but wrong for
biases, norm scales, layer scales and the cluster blocks' similarity alpha / beta (it would shrink
an affine shift or a gate towards a constant), and for the loss weighting's log-variances (it would
pull them back to their start). So only parameters with two or more dimensions decay.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from torch import nn

from training.engine.config import OptimSection

# AdamW moves a parameter by about lr a step, so at a network's lr (1e-3) the four log-variances of
# the uncertainty weighting would need over a thousand steps to reach their balance (log of each
# loss, up to ~1.6); SGD gets there in tens of steps. Ten times the lr lets them settle in one
# warm-up epoch of a short run.
ADAMW_WEIGHTING_LR_SCALE = 10.0


def scaled_lr(optim: OptimSection, batch: int) -> float:
    """The recipe's linear scaling: lr at the reference batch, times batch / reference."""
    return optim.lr * batch / optim.lr_reference_batch


def build_optimizer(model: nn.Module, extra: Iterable[nn.Parameter], optim: OptimSection, batch: int) -> torch.optim.Optimizer:
    """SGD (nesterov) or AdamW over three groups: decayed weights, undecayed others, undecayed
    ``extra`` (the loss weighting's parameters; under AdamW at ``ADAMW_WEIGHTING_LR_SCALE`` times
    the lr). Each group remembers its ``initial_lr`` for the schedule."""
    decay, no_decay = [], []
    for parameter in model.parameters():
        if parameter.requires_grad:
            (decay if parameter.ndim >= 2 else no_decay).append(parameter)
    weighting = [p for p in extra if p.requires_grad]
    lr = scaled_lr(optim, batch)
    weighting_lr = lr * ADAMW_WEIGHTING_LR_SCALE if optim.name == "adamw" else lr
    groups = [
        {"params": decay, "weight_decay": optim.weight_decay, "name": "weights"},
        {"params": no_decay, "weight_decay": 0.0, "name": "no_decay"},
        {"params": weighting, "lr": weighting_lr, "weight_decay": 0.0, "name": "loss_weighting"},
    ]
    groups = [g for g in groups if g["params"]]
    if optim.name == "adamw":
        optimizer: torch.optim.Optimizer = torch.optim.AdamW(groups, lr=lr, betas=(optim.momentum, 0.999))
    else:
        optimizer = torch.optim.SGD(groups, lr=lr, momentum=optim.momentum, nesterov=optim.nesterov and optim.momentum > 0)
    for group in optimizer.param_groups:
        group["initial_lr"] = group["lr"]
    return optimizer


def warmup_cosine_factor(step: int, warmup_steps: int, total_steps: int, min_ratio: float) -> float:
    """LR multiplier at optimiser step ``step`` (0-based): linear from 0 to 1 over the warm-up,
    then half a cosine from 1 to ``min_ratio`` at ``total_steps``; held there afterwards."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    span = max(total_steps - warmup_steps, 1)
    progress = min((step - warmup_steps) / span, 1.0)
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


class WarmupCosineSchedule:
    """Sets every group's lr to ``initial_lr * warmup_cosine_factor(step)`` before each step.

    Stepped once per optimiser step (not per epoch), so the warm-up is smooth even over few
    epochs. Its whole state is the step counter: resuming restores it exactly.
    """

    def __init__(self, optimizer: torch.optim.Optimizer, warmup_steps: int, total_steps: int, min_ratio: float) -> None:
        if total_steps < 1 or warmup_steps < 0:
            raise ValueError(f"schedule needs total_steps >= 1 and warmup_steps >= 0, got {total_steps}, {warmup_steps}")
        self.optimizer = optimizer
        self.warmup_steps = warmup_steps
        self.total_steps = total_steps
        self.min_ratio = min_ratio
        self.step_count = 0
        self.apply()

    def factor(self) -> float:
        return warmup_cosine_factor(self.step_count, self.warmup_steps, self.total_steps, self.min_ratio)

    def apply(self) -> None:
        factor = self.factor()
        for group in self.optimizer.param_groups:
            group["lr"] = group["initial_lr"] * factor

    def step(self) -> None:
        """Advance to the next optimiser step's learning rate."""
        self.step_count += 1
        self.apply()

    def last_lr(self) -> float:
        return float(self.optimizer.param_groups[0]["lr"])

    def state_dict(self) -> dict[str, int]:
        return {"step_count": self.step_count, "warmup_steps": self.warmup_steps, "total_steps": self.total_steps}

    def load_state_dict(self, state: dict[str, int]) -> None:
        """Restore the step; the warm-up and total lengths come from the (possibly extended) run."""
        self.step_count = int(state["step_count"])
        self.apply()

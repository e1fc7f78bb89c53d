"""Exponential moving average of the model weights (the YOLOX ModelEMA recipe).

The effective decay ramps up as ``decay * (1 - exp(-updates / tau))``: at the start the average
follows the fast-changing weights closely, later it averages over ~1 / (1 - decay) steps. The
averaged copy is what validation scores and what inference loads, because it is smoother than the
last step's weights.
"""

from __future__ import annotations

import copy
import math

import torch
from torch import nn


class ModelEMA:
    """An eval-mode copy of ``model`` updated after each optimiser step; float tensors are averaged,
    integer buffers (BatchNorm's batch counter) copied."""

    def __init__(self, model: nn.Module, decay: float = 0.9999, tau: float = 2000.0) -> None:
        self.module = copy.deepcopy(model).eval()
        for parameter in self.module.parameters():
            parameter.requires_grad_(False)
        self.decay = decay
        self.tau = tau
        self.updates = 0

    def current_decay(self) -> float:
        return self.decay * (1 - math.exp(-self.updates / self.tau))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        decay = self.current_decay()
        source = model.state_dict()
        for name, average in self.module.state_dict().items():
            value = source[name].detach()
            if average.dtype.is_floating_point:
                average.mul_(decay).add_(value.to(average.dtype), alpha=1 - decay)
            else:
                average.copy_(value)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The averaged weights alone: a plain model state dict (checkpoint key "ema")."""
        return self.module.state_dict()

    def load_state_dict(self, state: dict[str, torch.Tensor], updates: int) -> None:
        self.module.load_state_dict(state)
        self.updates = updates

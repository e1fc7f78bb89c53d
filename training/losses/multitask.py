"""Weighting of the four sub-task losses {box, obj, cls, seg} into the one loss to backpropagate
(the paper's uncertainty weighting, equation 10, and the alternatives of its comparison of
multi-task training methods: docs/reference.md, "The paper"), behind one interface:

    total = weighting(losses, shared_parameters)  # then total.backward(); optimiser.step()

Learned weights live in the weighting module's own parameters, so the optimiser must be given
``weighting.parameters()`` too (without weight decay, which would pull them to their start).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

TASKS: tuple[str, ...] = ("box", "obj", "cls", "seg")

# The released code's fixed weights (docs/reference.md, "Structure"): detection box : obj : cls =
# 1 : 2 : 2, segmentation x 5.
REFERENCE_MANUAL_WEIGHTS: dict[str, float] = {"box": 1.0, "obj": 2.0, "cls": 2.0, "seg": 5.0}


class LossWeighting(nn.Module, ABC):
    """Common interface: ``forward(losses, shared_parameters) -> total`` and ``weights()`` for logs."""

    def __init__(self, task_names: Sequence[str] = TASKS) -> None:
        super().__init__()
        if len(set(task_names)) != len(task_names) or not task_names:
            raise ValueError(f"task names must be distinct and non-empty, got {tuple(task_names)}")
        self.task_names = tuple(task_names)

    def stack(self, losses: Mapping[str, Tensor]) -> Tensor:
        """The losses as a (T,) tensor in ``task_names`` order; the keys must match exactly."""
        if set(losses) != set(self.task_names):
            raise ValueError(
                f"{type(self).__name__} got losses {sorted(losses)}, expected exactly {sorted(self.task_names)}"
            )
        return torch.stack([losses[name].float().reshape(()) for name in self.task_names])

    @abstractmethod
    def weights(self) -> dict[str, float]:
        """The weight each task's loss currently gets, for logging."""

    @abstractmethod
    def forward(self, losses: Mapping[str, Tensor], shared_parameters: Sequence[Tensor] | None = None) -> Tensor:
        """The total loss to backpropagate; ``shared_parameters`` only for gradient-based methods."""


class ManualWeighting(LossWeighting):
    """Fixed weights: total = sum_i w_i L_i."""

    def __init__(self, weights: Mapping[str, float] = REFERENCE_MANUAL_WEIGHTS) -> None:
        super().__init__(tuple(weights))
        self.register_buffer("task_weights", torch.tensor([float(weights[n]) for n in self.task_names]))

    def weights(self) -> dict[str, float]:
        return dict(zip(self.task_names, self.task_weights.tolist()))

    def forward(self, losses: Mapping[str, Tensor], shared_parameters: Sequence[Tensor] | None = None) -> Tensor:
        return (self.task_weights * self.stack(losses)).sum()


class UncertaintyWeighting(LossWeighting):
    """Homoscedastic uncertainty weighting (Kendall, Gal & Cipolla, CVPR 2018) as the paper's
    equation (hu-mtl) writes it: sum_i L_i / sigma_i^2 + log sigma_i for all four sub-tasks.

    With the learned s_i = log sigma_i^2 (stable: no division, sigma never 0) that is
    total = sum_i exp(-s_i) L_i + 0.5 s_i, the "0.5 variant"; its minimum over s_i is at
    s_i = log(2 L_i). s starts at 0 (all weights 1).
    """

    def __init__(self, task_names: Sequence[str] = TASKS) -> None:
        super().__init__(task_names)
        self.log_var = nn.Parameter(torch.zeros(len(self.task_names)))

    def log_variances(self) -> dict[str, float]:
        return dict(zip(self.task_names, self.log_var.detach().tolist()))

    def weights(self) -> dict[str, float]:
        return dict(zip(self.task_names, torch.exp(-self.log_var.detach()).tolist()))

    def forward(self, losses: Mapping[str, Tensor], shared_parameters: Sequence[Tensor] | None = None) -> Tensor:
        return (torch.exp(-self.log_var) * self.stack(losses) + 0.5 * self.log_var).sum()


def task_gradients(
    losses: Tensor, shared_parameters: Sequence[Tensor] | None, method: str
) -> list[list[Tensor]]:
    """Gradient of each task's loss with respect to the shared parameters (zeros where unused)."""
    if not shared_parameters:
        raise ValueError(
            f"{method} needs shared_parameters: pass the parameters that all tasks share, e.g. "
            f"list(model.backbone.parameters()) or the last shared layer's for GradNorm"
        )
    params = list(shared_parameters)
    gradients = []
    for loss in losses:
        grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
        gradients.append([torch.zeros_like(p) if g is None else g for p, g in zip(params, grads)])
    return gradients


class GradNorm(LossWeighting):
    """GradNorm (Chen, Badrinarayanan, Lee & Rabinovich, ICML 2018).

    Learned weights w_i (start 1, renormalised to sum to T before each use). With G_i the norm of
    the gradient of w_i L_i over the shared parameters, r_i the inverse training rate
    (L_i / L_i(0)) / mean_j (L_j / L_j(0)), the weights descend
    L_grad = sum_i |G_i - mean_j(G_j) * r_i^alpha| (target held constant), while the network
    descends sum_i w_i L_i. Both are in the returned total: L_grad reaches only w, the weighted
    sum only the network. Costs one extra backward pass per task through the shared parameters.
    """

    def __init__(self, task_names: Sequence[str] = TASKS, alpha: float = 1.5) -> None:
        super().__init__(task_names)
        self.alpha = alpha
        self.task_weights = nn.Parameter(torch.ones(len(self.task_names)))
        self.register_buffer("initial_losses", torch.zeros(len(self.task_names)))
        self.register_buffer("started", torch.tensor(False))

    def weights(self) -> dict[str, float]:
        return dict(zip(self.task_names, self.task_weights.detach().tolist()))

    def forward(self, losses: Mapping[str, Tensor], shared_parameters: Sequence[Tensor] | None = None) -> Tensor:
        stacked = self.stack(losses)
        gradients = task_gradients(stacked, shared_parameters, "GradNorm")
        with torch.no_grad():
            count = len(self.task_names)
            self.task_weights.clamp_(min=1e-6).mul_(count / self.task_weights.sum())
            if not self.started:
                self.initial_losses.copy_(stacked.detach().clamp(min=1e-12))
                self.started.fill_(True)
            grad_norms = torch.stack([torch.sqrt(sum((g.float() ** 2).sum() for g in gs)) for gs in gradients])
            loss_ratio = stacked.detach() / self.initial_losses
            inverse_rate = loss_ratio / loss_ratio.mean()
        weighted_norms = self.task_weights * grad_norms  # G_i, differentiable in w_i only
        target = (weighted_norms.mean() * inverse_rate**self.alpha).detach()
        gradnorm_loss = (weighted_norms - target).abs().sum()
        return (self.task_weights.detach() * stacked).sum() + gradnorm_loss


def min_norm_weights(gram: Tensor, max_iterations: int = 250, tolerance: float = 1e-6) -> Tensor:
    """The point alpha of the simplex minimising ||sum_i alpha_i g_i||^2, given gram[i, j] = g_i . g_j.

    Frank-Wolfe with exact line search (Sener & Koltun 2018, Algorithm 2): each step moves toward
    the vertex e_t with the smallest (gram alpha)_t by the two-point closed form
    gamma = (v.v - v.g_t) / (v.v - 2 v.g_t + g_t.g_t), v = sum_i alpha_i g_i, clipped to [0, 1].
    For two tasks one step reaches the closed-form optimum.
    """
    gram = gram.double()
    count = len(gram)
    alpha = torch.full((count,), 1.0 / count, dtype=gram.dtype, device=gram.device)
    for _ in range(max_iterations):
        gram_alpha = gram @ alpha
        vertex = int(torch.argmin(gram_alpha))
        v_v = alpha @ gram_alpha
        v_g = gram_alpha[vertex]
        g_g = gram[vertex, vertex]
        denominator = v_v - 2 * v_g + g_g
        if denominator <= 1e-20:  # v already is g_t (or all gradients vanish): nothing to gain
            break
        gamma = ((v_v - v_g) / denominator).clamp(0.0, 1.0)
        step = -gamma * alpha
        step[vertex] += gamma
        alpha = alpha + step
        if step.abs().sum() < tolerance:
            break
    return alpha.float()


class MGDA(LossWeighting):
    """MGDA (Sener & Koltun, NeurIPS 2018): each step, the task weights are the min-norm convex
    combination of the task gradients over the shared parameters (a common descent direction,
    Pareto-stationary when it is 0); total = sum_i alpha_i L_i with alpha held constant.

    Gradients are used as they are (no loss or norm normalisation). Costs one extra backward pass
    per task through the shared parameters.
    """

    def __init__(self, task_names: Sequence[str] = TASKS) -> None:
        super().__init__(task_names)
        self.register_buffer("last_weights", torch.full((len(self.task_names),), 1.0 / len(self.task_names)))

    def weights(self) -> dict[str, float]:
        return dict(zip(self.task_names, self.last_weights.tolist()))

    def forward(self, losses: Mapping[str, Tensor], shared_parameters: Sequence[Tensor] | None = None) -> Tensor:
        stacked = self.stack(losses)
        gradients = task_gradients(stacked, shared_parameters, "MGDA")
        with torch.no_grad():
            flat = torch.stack([torch.cat([g.reshape(-1).float() for g in grads]) for grads in gradients])
            self.last_weights.copy_(min_norm_weights(flat @ flat.T).to(self.last_weights))
        return (self.last_weights * stacked).sum()


WEIGHTINGS: dict[str, type[LossWeighting]] = {
    "uncertainty": UncertaintyWeighting,
    "manual": ManualWeighting,
    "gradnorm": GradNorm,
    "mgda": MGDA,
}


def build_weighting(name: str, **kwargs: object) -> LossWeighting:
    """The weighting called ``name`` ("uncertainty", "manual", "gradnorm", "mgda")."""
    if name not in WEIGHTINGS:
        raise ValueError(f"unknown loss weighting {name!r}; choose one of {', '.join(WEIGHTINGS)}")
    return WEIGHTINGS[name](**kwargs)

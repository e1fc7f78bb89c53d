"""How much each Contextual Clustering block changes what flows through it.

A CoC block is residual, x + ls * CoC(GN(x)) then x + ls * MLP(GN(x)), with its layer scales ls
starting at ``ModelConfig.layer_scale``. Its *residual share* ||block(x) - x|| / ||x|| says whether
training has switched it on: a block whose share stays near its starting scale is an identity
that costs compute and adds little. The released code starts at 1e-5 (docs/reference.md)
for 100 epochs of 54,120 frames; after a short schedule the shares tell whether the blocks woke up.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from training.model.coc import ContextClusterBlock


@dataclass(frozen=True)
class BlockActivity:
    name: str  # the block's module name inside the model
    share: float  # mean over frames of ||block(x) - x|| / ||x||
    layer_scales: tuple[float, float]  # mean |ls| of the clustering and the MLP branch


def residual_shares(model: nn.Module, images: Tensor, radar: Tensor | None) -> list[BlockActivity]:
    """Every CoC block's residual share on a batch of normalised images (B, 3, H, W) and REVP maps
    (B, 4, H, W), averaged over the batch's frames, in the order the blocks run."""
    shares: dict[str, Tensor] = {}

    def recorder(name: str):
        def record(_module: nn.Module, inputs: tuple[Tensor, ...], output: Tensor) -> None:
            tokens = inputs[0].flatten(1)
            change = (output.flatten(1) - tokens).norm(dim=1) / tokens.norm(dim=1).clamp_min(1e-12)
            shares[name] = change.mean()

        return record

    blocks = {name: module for name, module in model.named_modules() if isinstance(module, ContextClusterBlock)}
    handles = [block.register_forward_hook(recorder(name)) for name, block in blocks.items()]
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            model(images, radar)
    finally:
        model.train(was_training)
        for handle in handles:
            handle.remove()
    return [
        BlockActivity(
            name,
            float(share),
            (float(blocks[name].scale1.detach().abs().mean()), float(blocks[name].scale2.detach().abs().mean())),
        )
        for name, share in shares.items()
    ]


def plot_shares(runs: dict[str, list[BlockActivity]], path: str | Path) -> Path:
    """A PNG of every block's residual share (log scale), one bar colour per run, blocks in the
    order they run from the top: where a run's bars sit at its starting layer scale, its blocks
    are asleep."""
    from matplotlib.figure import Figure

    names = [block.name for block in next(iter(runs.values()))]
    figure = Figure(figsize=(9, 0.28 * len(names) * len(runs) / 1.6 + 1.5), layout="constrained")
    axis = figure.add_subplot()
    height = 0.8 / len(runs)
    for offset, (label, blocks) in enumerate(runs.items()):
        positions = np.arange(len(blocks)) + offset * height
        axis.barh(positions, [block.share for block in blocks], height=height, label=label)
    axis.set_yticks(np.arange(len(names)) + 0.4 - height / 2, names, fontsize=7)
    axis.invert_yaxis()
    axis.set_xscale("log")
    axis.axvline(0.01, color="grey", linestyle=":", linewidth=1)
    axis.set_xlabel("residual share ||block(x) - x|| / ||x||  (dotted: 1 %)")
    axis.legend(loc="lower right", fontsize=8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    return path

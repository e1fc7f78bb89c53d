"""Batches and the seeded, multi-worker loader.

Determinism: the order of items comes from a generator seeded by (seed, epoch), and each item's
augmentation from (seed, epoch, index) (dataset.py), so the batches of an epoch are the same for
0, 2 or 8 workers and on every rerun. The loader's sampler passes the epoch with each index, so
persistent workers need no shared state; it counts epochs itself, and ``loader.sampler
.set_epoch(epoch)`` pins one (resuming at epoch 12 gives epoch 12's batches).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

from training.data.dataset import WaterScenesDataset

_SHUFFLE_STREAM = 11  # last SeedSequence key word: never 0 (trailing zeros are ignored)


@dataclass
class Batch:
    """B items: stacked tensors where every item has the same shape, lists where counts differ."""

    images: torch.Tensor  # (B, 3, H, W) uint8 RGB: normalise with normalize_images
    radar: torch.Tensor  # (B, 4, H, W) float32 REVP
    segmentation: torch.Tensor  # (B, H, W) int64, 255 = ignore
    boxes: list[torch.Tensor]  # B x (N_i, 4) float32 xyxy input pixels
    classes: list[torch.Tensor]  # B x (N_i,) int64
    frame_ids: list[str]
    conditions: list[dict[str, str]]

    def __len__(self) -> int:
        return len(self.frame_ids)

    def to(self, device: torch.device | str, non_blocking: bool = False) -> "Batch":
        def move(tensor: torch.Tensor) -> torch.Tensor:
            return tensor.to(device, non_blocking=non_blocking)

        return Batch(
            move(self.images), move(self.radar), move(self.segmentation),
            [move(b) for b in self.boxes], [move(c) for c in self.classes],
            list(self.frame_ids), [dict(c) for c in self.conditions],
        )

    def pin_memory(self) -> "Batch":
        """Called by the DataLoader when ``pin_memory=True`` (faster host-to-GPU copies)."""
        return Batch(
            self.images.pin_memory(), self.radar.pin_memory(), self.segmentation.pin_memory(),
            [b.pin_memory() for b in self.boxes], [c.pin_memory() for c in self.classes],
            self.frame_ids, self.conditions,
        )


def collate(items: Sequence[dict[str, Any]]) -> Batch:
    """Dataset items (all of one input size) into a ``Batch``."""
    if not items:
        raise ValueError("collate needs at least one item")
    shapes = {tuple(item["image"].shape) for item in items}
    if len(shapes) != 1:
        raise ValueError(f"items of different input sizes cannot share a batch: image shapes {sorted(shapes)}")
    return Batch(
        images=torch.stack([item["image"] for item in items]),
        radar=torch.stack([item["radar"] for item in items]),
        segmentation=torch.stack([item["segmentation"] for item in items]),
        boxes=[item["boxes"] for item in items],
        classes=[item["classes"] for item in items],
        frame_ids=[item["frame_id"] for item in items],
        conditions=[item["conditions"] for item in items],
    )


class EpochSampler(Sampler):
    """Indices of one epoch, seeded by (seed, epoch); with ``with_epoch``, ``(epoch, index)`` keys.

    Each pass counts the epoch up by one; ``set_epoch`` sets the next pass's epoch. In
    distributed mode a ``DistributedSampler`` picks this rank's share (its own seeded shuffle).
    """

    def __init__(
        self, size: int, shuffle: bool, seed: int, with_epoch: bool, distributed: DistributedSampler | None = None
    ) -> None:
        self.size, self.shuffle, self.seed, self.with_epoch = size, shuffle, seed, with_epoch
        self.distributed = distributed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.distributed) if self.distributed is not None else self.size

    def __iter__(self) -> Iterator[int | tuple[int, int]]:
        epoch, self.epoch = self.epoch, self.epoch + 1
        if self.distributed is not None:
            self.distributed.set_epoch(epoch)
            indices = list(self.distributed)
        elif self.shuffle:
            indices = np.random.default_rng([self.seed, epoch, _SHUFFLE_STREAM]).permutation(self.size).tolist()
        else:
            indices = list(range(self.size))
        return iter([(epoch, i) for i in indices] if self.with_epoch else indices)


def build_loader(
    dataset: Dataset,
    batch_size: int,
    shuffle: bool,
    workers: int,
    seed: int,
    distributed: bool = False,
    *,
    drop_last: bool = False,
    pin_memory: bool = False,
) -> DataLoader:
    """A DataLoader of ``Batch``es whose order and augmentation depend on ``seed`` and the epoch only.

    ``distributed`` shards the epoch over the ranks of the initialised process group. A dataset
    other than ``WaterScenesDataset`` (a torch ``Subset``, say) gets plain indices, so only its
    order follows the epoch.
    """
    if batch_size < 1 or workers < 0:
        raise ValueError(f"batch_size must be >= 1 and workers >= 0, got {batch_size} and {workers}")
    if not (isinstance(seed, (int, np.integer)) and seed >= 0):
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if workers > 0:
        # OpenCV's thread pool does not survive fork: a worker forked while the pool's threads
        # wait can hang in cv2 for ever (seen here, 1 run in 8). Without the pool, set before
        # any fork, OpenCV runs single-threaded in this process and in the workers, which are
        # the parallelism (torch sets its workers to one thread itself).
        cv2.setNumThreads(0)
    shard = None
    if distributed:
        if not (dist.is_available() and dist.is_initialized()):
            raise RuntimeError(
                "build_loader(distributed=True) needs torch.distributed initialised first "
                "(torch.distributed.init_process_group, as torchrun sets up); pass distributed=False for one process"
            )
        shard = DistributedSampler(dataset, shuffle=shuffle, seed=int(seed), drop_last=drop_last)
    sampler = EpochSampler(len(dataset), shuffle, int(seed), isinstance(dataset, WaterScenesDataset), shard)
    return DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        num_workers=workers,
        collate_fn=collate,
        pin_memory=pin_memory,
        drop_last=drop_last,
        generator=torch.Generator().manual_seed(int(seed)),
        persistent_workers=workers > 0,
    )

"""A resumable, rank-aware epoch sampler: the order depends only on (seed, epoch), so a resumed
run continues with exactly the indices an uninterrupted run would have used."""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch.utils.data import Sampler


class ResumableSampler(Sampler[int]):
    """Shuffles ``num_items`` indices per epoch with a generator seeded by ``(seed, epoch)``,
    splits them across ranks (padding by wrap-around so every rank gets the same count) and
    can start part-way through an epoch.

    Args:
        num_items: dataset length.
        seed: base seed of the run.
        rank, world_size: this process's share.
        shuffle: draw a permutation (training) or keep order (validation).
    """

    def __init__(self, num_items: int, seed: int, rank: int = 0, world_size: int = 1, shuffle: bool = True):
        if num_items <= 0:
            raise ValueError(f"ResumableSampler: num_items must be > 0, got {num_items}")
        self.num_items = num_items
        self.seed = seed
        self.rank = rank
        self.world_size = world_size
        self.shuffle = shuffle
        self.epoch = 0
        self.start = 0  # index (in this rank's sequence) to start from

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch = epoch
        self.start = start

    def _indices(self) -> list:
        if self.shuffle:
            g = torch.Generator()
            g.manual_seed(self.seed * 100003 + self.epoch)
            order = torch.randperm(self.num_items, generator=g).tolist()
        else:
            order = list(range(self.num_items))
        per_rank = -(-self.num_items // self.world_size)
        total = per_rank * self.world_size
        order = (order * (total // len(order) + 1))[:total]
        return order[self.rank : total : self.world_size]

    def __iter__(self) -> Iterator[int]:
        return iter(self._indices()[self.start :])

    def __len__(self) -> int:
        return -(-self.num_items // self.world_size) - self.start


def steps_per_epoch(num_items: int, batch_size: int, world_size: int = 1) -> int:
    """Complete optimiser steps of one epoch: ``num_items // (batch_size * world_size)``. The padded
    tail of a rank's share (``ResumableSampler`` wraps around) is not trained, so the count, and with
    it the schedule, only depends on the pairs per step, not on how they split over ranks."""
    return int(num_items) // (int(batch_size) * int(world_size))

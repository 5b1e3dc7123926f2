"""Plumbing shared by the real-data pair datasets (3DMatch, KITTI, ModelNet)."""

from __future__ import annotations

from torch.utils.data import Dataset


class PairDataset(Dataset):
    """A map-style dataset of pairs whose training augmentation is seeded by ``(seed, epoch, index)``."""

    epoch: int | None = None  # None until set_epoch: the draws then depend on (seed, index) only

    def set_epoch(self, epoch: int) -> None:
        """Training augmentation of epoch ``epoch`` (reproducible per (seed, epoch, index));
        the trainer calls this before each epoch."""
        self.epoch = int(epoch)

    def _check_index(self, index: int, name: str, what: str) -> int:
        """``index`` in ``[-len, len)`` as a non-negative index; IndexError otherwise."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"{name}: index {index} out of range for {len(self)} {what}")
        return index % len(self)

"""A training stream of real pairs with a fraction of generated ``synthetic-scenes`` pairs mixed in."""

from __future__ import annotations

import numpy as np
from torch.utils.data import Dataset

__all__ = ["MixedPairs", "ITEM_KEYS"]

# the keys every mixed item carries (a real ThreeDMatch train item's)
ITEM_KEYS = ("ref_points", "src_points", "transform", "scene", "ref_frame", "src_frame", "overlap")


class MixedPairs(Dataset):
    """``real`` pairs plus ``extra`` pairs such that ``extra`` makes up ``fraction`` of the stream.

    The length is ``round(len(real) / (1 - fraction))``; the first ``len(real)`` slots of a
    permutation drawn from ``default_rng([seed, 0x6d6978])`` are the real pairs, the rest the first
    items of ``extra`` (which must hold at least that many). Positions are therefore
    deterministic by seed; items keep :data:`ITEM_KEYS`, plus ``index`` (the position) and
    ``source`` (``"real"`` | ``"synthetic"``).
    """

    def __init__(self, real, extra, fraction: float, seed: int = 0):
        if not 0.0 <= fraction < 1.0:
            raise ValueError(f"MixedPairs: fraction expected in [0, 1) (data.synthetic_fraction), got {fraction!r}")
        n = len(real)
        total = int(round(n / (1.0 - fraction)))
        self.num_extra = total - n
        if self.num_extra > len(extra):
            raise ValueError(f"MixedPairs: extra expected at least {self.num_extra} pairs, got {len(extra)}")
        self.real, self.extra, self.fraction, self.seed = real, extra, float(fraction), int(seed)
        self.order = np.random.default_rng([self.seed, 0x6D6978]).permutation(total)

    def __len__(self) -> int:
        return len(self.order)

    @property
    def calibration_key(self) -> str:
        real = getattr(self.real, "calibration_key", None) or f"{type(self.real).__name__}(len={len(self.real)})"
        return f"MixedPairs({real},synthetic={self.num_extra},seed={self.seed})"

    def set_epoch(self, epoch: int) -> None:
        for ds in (self.real, self.extra):
            if hasattr(ds, "set_epoch"):
                ds.set_epoch(epoch)

    def __getitem__(self, index: int) -> dict:
        if not -len(self) <= index < len(self):
            raise IndexError(f"MixedPairs: index {index} out of range for {len(self)} pairs")
        index %= len(self)
        k = int(self.order[index])
        n = len(self.real)
        item = self.real[k] if k < n else self.extra[k - n]
        out = {key: item[key] for key in ITEM_KEYS}
        out.update(index=index, source="real" if k < n else "synthetic")
        return out

    def __repr__(self) -> str:
        return f"MixedPairs(real={len(self.real)}, synthetic={self.num_extra}, seed={self.seed})"

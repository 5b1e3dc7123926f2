"""Zero-padded batches of variable-length sequences (the clouds or regions of a training batch),
so that a layer runs once per batch instead of once per cloud."""

from __future__ import annotations

from collections.abc import Sequence

import torch


def sequence_mask(sizes: Sequence[int], device=None) -> torch.Tensor:
    """``(S, L) bool``, True for the first ``sizes[i]`` entries of row ``i``; ``L = max(sizes)``."""
    length = max(sizes) if len(sizes) else 0
    lengths = torch.as_tensor(list(sizes), dtype=torch.long, device=device)
    return torch.arange(length, device=device)[None, :] < lengths[:, None]


def pad_rows(flat: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Rows of consecutive sequences ``flat (sum sizes, *F)`` -> ``(S, L, *F)`` zero-padded along
    ``mask (S, L)`` (differentiable)."""
    padded = flat.new_zeros(*mask.shape, *flat.shape[1:])
    padded[mask] = flat
    return padded

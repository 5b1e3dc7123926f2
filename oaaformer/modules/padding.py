"""Zero-padded batches of variable-length sequences (the clouds or regions of a training batch),
so that a layer runs once per batch instead of once per cloud.

The sizes are host integers, so padding and unpadding are slices and copies: no boolean indexing,
whose output size a GPU would first have to report back to the host.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch.nn.utils.rnn import pad_sequence


def sequence_mask(sizes: Sequence[int], device=None) -> torch.Tensor:
    """``(S, L) bool``, True for the first ``sizes[i]`` entries of row ``i``; ``L = max(sizes)``."""
    length = max(sizes) if len(sizes) else 0
    lengths = torch.as_tensor(list(sizes), dtype=torch.long, device=device)
    return torch.arange(length, device=device)[None, :] < lengths[:, None]


def pad_rows(flat: torch.Tensor, sizes: Sequence[int]) -> torch.Tensor:
    """Rows of consecutive sequences ``flat (sum sizes, *F)`` -> ``(S, L, *F)``, each sequence
    zero-padded to ``L = max(sizes)`` (differentiable)."""
    sizes = [int(n) for n in sizes]
    if sum(sizes) != flat.shape[0]:
        raise ValueError(f"pad_rows: sizes {sizes} do not add up to the {flat.shape[0]} rows of flat")
    if not sizes:
        return flat.new_zeros(0, 0, *flat.shape[1:])
    return pad_sequence(list(flat.split(sizes)), batch_first=True)


def unpad_rows(padded: torch.Tensor, sizes: Sequence[int]) -> torch.Tensor:
    """Inverse of :func:`pad_rows`: ``padded (S, L, *F)`` -> ``(sum sizes, *F)``, the first
    ``sizes[i]`` rows of every sequence ``i`` (differentiable)."""
    if len(sizes) != padded.shape[0]:
        raise ValueError(f"unpad_rows: {len(sizes)} sizes for {padded.shape[0]} sequences")
    if len(sizes) == 1:
        return padded[0, : int(sizes[0])]
    return torch.cat([padded[i, : int(n)] for i, n in enumerate(sizes)])

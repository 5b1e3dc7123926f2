"""Row gathers whose backward pass is fast on the GPU.

``table[index]`` (advanced indexing) differentiates through ``index_put_(accumulate=True)``,
which on CUDA sorts the indices before accumulating; for the neighbour gathers of KPConv and
pooling, where every row is gathered tens of times, that sort dominated a whole training step.
``index_select`` gives the same forward values and accumulates its gradient with ``index_add_``
(atomic adds on CUDA).
"""

from __future__ import annotations

import torch

__all__ = ["index_rows"]


def index_rows(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``table[index]`` for a ``(m, C)`` table and an int64 ``index`` of any shape ``(...)``.

    Returns ``(..., C)``, equal to advanced indexing in value and gradient (up to the order of
    floating-point additions in the gradient on CUDA).
    """
    if table.dim() != 2:
        raise ValueError(f"index_rows: table expected (m, C), got shape {tuple(table.shape)}")
    flat = table.index_select(0, index.reshape(-1))
    return flat.view(*index.shape, table.shape[1])

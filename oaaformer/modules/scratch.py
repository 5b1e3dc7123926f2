"""Reusable per-thread buffers for the large temporaries of CPU inference.

A fresh tensor of a few hundred MB costs a page fault per page on every forward: the C allocator
hands blocks that large straight back to the operating system when they are freed, so the next
forward maps and zeroes them again. On the CPU that costs as much as filling the tensor (the
coarse structure embedding of a 3DMatch pair is two such tensors, see docs/benchmarks.md). A
long-lived process that registers many pairs keeps one buffer per slot instead.
"""

from __future__ import annotations

import math
import threading

import torch


class ScratchBuffers:
    """Named buffers, one set per thread, grown on demand and reused between calls.

    A buffer returned for ``slot`` stays valid until the next :meth:`get` of the same slot in the
    same thread, so a caller must not hand it out beyond one forward. Copies and pickles of the
    owner start empty (nothing of a buffer is state).

    Args:
        max_elements: largest buffer kept, in elements; a larger request gets None (the caller
            allocates a fresh tensor, freed after use). 0 disables the buffers.
    """

    def __init__(self, max_elements: int):
        if not isinstance(max_elements, int) or isinstance(max_elements, bool) or max_elements < 0:
            raise ValueError(f"ScratchBuffers: max_elements must be an int >= 0, got {max_elements!r}")
        self.max_elements = max_elements
        self._local = threading.local()

    def get(self, slot: str, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor | None:
        """A contiguous CPU tensor of ``shape`` and ``dtype`` (uninitialised), or None above the limit."""
        numel = math.prod(shape)
        if numel == 0 or numel > self.max_elements:
            return None
        store = self._store()
        buf = store.get(slot)
        if buf is None or buf.dtype != dtype or buf.numel() < numel:
            store.pop(slot, None)  # free the old buffer before the new one is allocated
            buf = store[slot] = torch.empty(numel, dtype=dtype)
        return buf[:numel].view(shape)

    def clear(self) -> None:
        """Free this thread's buffers."""
        self._store().clear()

    def nbytes(self) -> int:
        """Bytes held by this thread's buffers."""
        return sum(b.numel() * b.element_size() for b in self._store().values())

    def _store(self) -> dict[str, torch.Tensor]:
        store = getattr(self._local, "buffers", None)
        if store is None:
            store = self._local.buffers = {}
        return store

    def __reduce__(self):
        return (ScratchBuffers, (self.max_elements,))

    def __repr__(self) -> str:
        return f"ScratchBuffers(max_elements={self.max_elements})"

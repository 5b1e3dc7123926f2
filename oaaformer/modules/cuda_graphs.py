"""Fixed-shape GPU inference work replayed as CUDA graphs.

A GPU forward of these models is bound by the host launching kernels: the 100 Sinkhorn rounds
alone are 600 launches of small kernels. A CUDA graph records such a sequence once per input
shape and replays it with one launch. The inputs are copied into the graph's own buffers, and
their leading (batch) axis is padded up to a multiple of ``bucket`` so that a handful of graphs
serve every batch size; the work must treat batch entries independently (padding rows then
change nothing in the real ones).

Graphs are used for CUDA tensors outside autograd only (``torch.no_grad`` or inputs that need no
gradient), never while another graph is being captured, and not when the environment variable
``OAAFORMER_CUDA_GRAPHS`` is ``0`` (the eager kernels then run, with the same numbers up to
rounding).

Usage::

    rounds = GraphCache(lambda z, mu, nu: sinkhorn_rounds(z, mu, nu, 100))
    if rounds.applies(z):
        out = rounds(z, mu, nu)      # (M, R, C): one replay instead of 600 launches
"""

from __future__ import annotations

import os
import warnings
from collections import OrderedDict
from collections.abc import Callable

import torch
from torch import Tensor

__all__ = ["GraphCache", "cuda_graphs_enabled"]


def cuda_graphs_enabled() -> bool:
    """False when ``OAAFORMER_CUDA_GRAPHS=0`` is set (read at every call, so tests can switch it)."""
    return os.environ.get("OAAFORMER_CUDA_GRAPHS", "1").strip() != "0"


class GraphCache:
    """CUDA graphs of ``fn`` keyed by the inputs' padded shapes, dtypes and device.

    Args:
        fn: ``fn(*inputs) -> Tensor``, a fixed sequence of GPU kernels (no host synchronisation,
            no data-dependent shapes) whose output row ``i`` depends on the inputs' rows ``i`` only.
        bucket: the leading axis is padded (with zeros) to a multiple of this.
        max_graphs: graphs kept; the least recently used one is dropped beyond it.
    """

    def __init__(self, fn: Callable[..., Tensor], bucket: int = 64, max_graphs: int = 16):
        if bucket < 1 or max_graphs < 1:
            raise ValueError(f"GraphCache: bucket and max_graphs must be >= 1, got {bucket} and {max_graphs}")
        self.fn, self.bucket, self.max_graphs = fn, int(bucket), int(max_graphs)
        self.failed = False  # a capture failed: this cache runs fn eagerly from then on
        self._graphs: OrderedDict[tuple, tuple[torch.cuda.CUDAGraph, list[Tensor], Tensor]] = OrderedDict()

    @staticmethod
    def applies(*inputs: Tensor) -> bool:
        """True where a replay may stand in for the eager call (see the module docstring)."""
        if not cuda_graphs_enabled() or not all(t.is_cuda for t in inputs):
            return False
        if torch.is_grad_enabled() and any(t.requires_grad for t in inputs):
            return False
        return not torch.cuda.is_current_stream_capturing()

    def __len__(self) -> int:
        return len(self._graphs)

    def __call__(self, *inputs: Tensor) -> Tensor:
        """``fn(*inputs)`` by a graph replay. Every input has the same leading size ``M``; returns
        a new ``(M, ...)`` tensor (the graph's output buffer is reused by the next replay)."""
        m = inputs[0].shape[0]
        if any(t.shape[0] != m for t in inputs):
            raise ValueError(
                f"GraphCache: inputs must share their leading size, got {[tuple(t.shape) for t in inputs]}"
            )
        if m == 0 or self.failed:
            return self.fn(*inputs)
        padded = -(-m // self.bucket) * self.bucket
        key = (padded, inputs[0].device) + tuple((tuple(t.shape[1:]), t.dtype) for t in inputs)
        entry = self._graphs.get(key)
        if entry is None:
            try:
                entry = self._capture(padded, inputs)
            except RuntimeError as exc:  # e.g. a driver without graph support: the eager kernels still work
                self.failed = True
                self._graphs.clear()
                warnings.warn(
                    f"CUDA graph capture failed, running eagerly instead: {exc}", RuntimeWarning, stacklevel=2
                )
                return self.fn(*inputs)
            self._graphs[key] = entry
            while len(self._graphs) > self.max_graphs:
                self._graphs.popitem(last=False)
        else:
            self._graphs.move_to_end(key)
        graph, static_inputs, static_output = entry
        with torch.no_grad():
            for buf, t in zip(static_inputs, inputs):
                buf[:m].copy_(t)  # rows past m hold zeros or an earlier batch's finite rows: both harmless
            graph.replay()
            return static_output[:m].clone()

    def _capture(self, padded: int, inputs: tuple[Tensor, ...]):
        static_inputs = [t.new_zeros((padded, *t.shape[1:])) for t in inputs]
        with torch.no_grad():
            # warm up on a side stream first (lazy initialisation must not be recorded)
            side = torch.cuda.Stream(device=inputs[0].device)
            side.wait_stream(torch.cuda.current_stream(inputs[0].device))
            with torch.cuda.stream(side):
                self.fn(*static_inputs)
            torch.cuda.current_stream(inputs[0].device).wait_stream(side)
            graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(graph):
                static_output = self.fn(*static_inputs)
        return graph, static_inputs, static_output

"""The CUDA graph cache's bookkeeping, run on the CPU with the graph itself replaced by a stand-in
(replays on a GPU are tested in the modules that use the cache)."""

from __future__ import annotations

import pytest
import torch

from oaaformer.modules import cuda_graphs


def test_graphs_never_apply_to_cpu_tensors_or_when_switched_off(monkeypatch):
    assert not cuda_graphs.GraphCache.applies(torch.zeros(3))
    monkeypatch.setenv("OAAFORMER_CUDA_GRAPHS", "0")
    assert not cuda_graphs.cuda_graphs_enabled()
    monkeypatch.setenv("OAAFORMER_CUDA_GRAPHS", "1")
    assert cuda_graphs.cuda_graphs_enabled()


def test_bad_arguments():
    with pytest.raises(ValueError, match="bucket and max_graphs"):
        cuda_graphs.GraphCache(lambda x: x, bucket=0)
    cache = cuda_graphs.GraphCache(lambda x, y: x + y)
    with pytest.raises(ValueError, match="leading size"):
        cache(torch.zeros(2, 1), torch.zeros(3, 1))


class _FakeGraph:
    """Stands in for ``torch.cuda.CUDAGraph`` on the CPU: "recording" remembers the function and
    the output it wrote; a replay runs it again on the same (static) inputs and writes the same
    output buffer, as a real replay does."""

    def __init__(self):
        self.fn = None

    def replay(self):
        self.output.copy_(self.fn())


def test_cache_logic_buckets_copies_and_evicts(monkeypatch):
    """Bucketing of the leading axis, static input copies, a fresh output per call, one graph per
    bucket and key, least-recently-used eviction (the CUDA parts replaced by a CPU stand-in)."""
    captured = []

    def capture(self, padded, inputs):
        static_inputs = [t.new_zeros((padded, *t.shape[1:])) for t in inputs]
        graph = _FakeGraph()
        graph.fn = lambda: self.fn(*static_inputs)
        graph.output = self.fn(*static_inputs)
        captured.append(padded)
        return graph, static_inputs, graph.output

    monkeypatch.setattr(cuda_graphs.GraphCache, "_capture", capture)
    cache = cuda_graphs.GraphCache(lambda a, b: a * 2 + b.sum(1, keepdim=True), bucket=4, max_graphs=2)
    a1, b1 = torch.arange(3.0)[:, None], torch.ones(3, 5)
    out1 = cache(a1, b1)
    torch.testing.assert_close(out1, a1 * 2 + 5)
    a2, b2 = torch.full((4, 1), 7.0), torch.zeros(4, 5)
    out2 = cache(a2, b2)  # same bucket (4): replayed, and out1 is not overwritten
    torch.testing.assert_close(out2, torch.full((4, 1), 14.0))
    torch.testing.assert_close(out1, a1 * 2 + 5)
    assert captured == [4] and len(cache) == 1
    cache(torch.zeros(5, 1), torch.zeros(5, 5))  # bucket 8
    cache(torch.zeros(9, 1), torch.zeros(9, 5))  # bucket 12: the least recently used (4) goes
    assert captured == [4, 8, 12] and len(cache) == 2
    torch.testing.assert_close(cache(a1, b1), a1 * 2 + 5)  # recaptured
    assert captured == [4, 8, 12, 4]
    # a failed capture (no graph support) runs the kernels eagerly from then on, with a warning

    def broken(self, padded, inputs):
        raise RuntimeError("no graphs here")

    monkeypatch.setattr(cuda_graphs.GraphCache, "_capture", broken)
    fresh = cuda_graphs.GraphCache(lambda a: a + 1)
    with pytest.warns(RuntimeWarning, match="running eagerly"):
        torch.testing.assert_close(fresh(torch.zeros(2)), torch.ones(2))
    assert fresh.failed and len(fresh) == 0
    torch.testing.assert_close(fresh(torch.ones(3)), torch.full((3,), 2.0))

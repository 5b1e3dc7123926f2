#!/usr/bin/env python
"""Benchmark the fine level's 100-round Sinkhorn: one autograd node vs the unrolled rounds.

``LearnableLogOptimalTransport`` runs its rounds as one autograd node that keeps only the
per-round log-sum-exps (``oaaformer/modules/matching/sinkhorn.py``). The peer is the same
arithmetic as plain autograd ops (two log-sum-exps per round, each keeping its full input for the
backward pass), the form of the GeoTransformer reference code. Each case is a training-style
forward + backward on random scores of ``M`` patch pairs of ``K`` x ``K`` points.

    python tools/bench_sinkhorn.py                      # CPU (threads: torch's default)
    python tools/bench_sinkhorn.py --device cuda

Prints wall time per forward + backward (median), peak memory (CPU: the process's resident-set
high-water mark, one fresh process per case; CUDA: ``max_memory_allocated``) and the dispatched
aten ops. Not a test; results go to docs/benchmarks.md ("Sinkhorn as one autograd node").
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from torch.utils._python_dispatch import TorchDispatchMode

import oaaformer.modules.matching.sinkhorn as sinkhorn

from measure import cuda_sync, device_label, peak_rss_mib, side_by_side

CASES = {  # name: (M patch pairs, K points per patch)
    "modelnet preset, batch 4 (4 x 128 patches of 128)": (512, 128),
    "3dmatch preset, batch 1 (256 patches of 64)": (256, 64),
    "3dmatch preset, batch 4 (4 x 256 patches of 64)": (1024, 64),
}


def _unrolled(z, log_mu, log_nu, num_iterations, in_place):
    """The rounds as plain autograd ops (the peer)."""
    v = torch.zeros_like(log_nu)
    for _ in range(num_iterations):
        u = log_mu - torch.logsumexp(z + v.unsqueeze(1), dim=2)
        v = log_nu - torch.logsumexp(z + u.unsqueeze(2), dim=1)
    return z + u.unsqueeze(2) + v.unsqueeze(1)


class _CountOps(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.count += 1
        return func(*args, **(kwargs or {}))


def _step(method: str, M: int, K: int, device: torch.device, iterations: int, count: bool = False):
    """One forward + backward; returns the dispatched op count when ``count``."""
    original = sinkhorn._SinkhornIterations.apply
    if method == "unrolled":
        sinkhorn._SinkhornIterations.apply = _unrolled
    try:
        ot = sinkhorn.LearnableLogOptimalTransport(iterations).to(device)
        scores = torch.randn(M, K, K, device=device, generator=None).requires_grad_(True)
        mode = _CountOps() if count else None
        if mode is not None:
            mode.__enter__()
        try:
            out = ot(scores)
            out[:, :K, :K].diagonal(dim1=1, dim2=2).sum().backward()
        finally:
            if mode is not None:
                mode.__exit__(None, None, None)
        return mode.count if mode is not None else None
    finally:
        sinkhorn._SinkhornIterations.apply = original


def measure(method: str, M: int, K: int, device: torch.device, iterations: int, repeats: int) -> dict:
    torch.manual_seed(0)
    _step(method, M, K, device, iterations)  # warm-up
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times = []
    for _ in range(repeats):
        cuda_sync(device)
        t0 = time.perf_counter()
        _step(method, M, K, device, iterations)
        cuda_sync(device)
        times.append(time.perf_counter() - t0)
    if device.type == "cuda":
        peak_mib = torch.cuda.max_memory_allocated(device) / 2**20
    else:
        peak_mib = peak_rss_mib()
    ops = _step(method, M, K, device, iterations, count=True)
    return {"seconds": statistics.median(times), "peak_mib": peak_mib, "ops": ops}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--one", nargs=3, metavar=("METHOD", "M", "K"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    device = torch.device(args.device)
    if args.one:  # child process of a CPU case: a clean resident-set high-water mark
        method, M, K = args.one
        print(json.dumps(measure(method, int(M), int(K), device, args.iterations, args.repeats)))
        return
    print(
        f"# Sinkhorn, {args.iterations} rounds, forward + backward, {device_label(device)}, torch {torch.__version__}"
    )
    print("| case | method | time (s) | peak memory (MiB) | dispatched ops |")
    print("|---|---|---:|---:|---:|")
    methods = [("unrolled", "unrolled autograd (peer)"), ("node", "one autograd node")]
    rows = side_by_side(
        __file__,
        device,
        CASES,
        methods,
        ["--iterations", args.iterations, "--repeats", args.repeats],
        lambda method, M, K: measure(method, M, K, device, args.iterations, args.repeats),
    )
    for name, label, row in rows:
        print(f"| {name} | {label} | {row['seconds']:.3f} | {row['peak_mib']:.0f} | {row['ops']} |", flush=True)


if __name__ == "__main__":
    main()

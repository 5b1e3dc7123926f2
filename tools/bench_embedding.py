#!/usr/bin/env python
"""Benchmark the geometric structure embedding's training memory: one autograd node vs plain ops.

``GeometricStructureEmbedding`` computes ``W_D e(rho) + max_m W_A e(alpha_m)`` as one autograd
node that keeps the geometry and the winning neighbour per channel and recomputes the sinusoidal
codes in the backward pass (``oaaformer/modules/geotransformer/embedding.py``). The peer is the same
formula as plain autograd ops (``Linear(sinusoidal_embedding(.))`` and a max over the neighbours),
which keeps every projection's codes. Each case embeds ``S`` clouds of ``n`` superpoints
(forward + backward of a sum over the embeddings), as one training step of a preset does.

    python tools/bench_embedding.py                     # CPU (threads: torch's default)
    python tools/bench_embedding.py --device cuda

Prints wall time (median) and peak memory (CPU: resident-set high-water mark of a fresh process
per case; CUDA: ``max_memory_allocated``). Not a test; results go to docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from oaaformer.modules.geotransformer.embedding import (
    GeometricStructureEmbedding,
    angle_knn,
    embedding_indices,
    sinusoidal_embedding,
)

from measure import cuda_sync, device_label, peak_rss_mib, side_by_side

CASES = {  # name: (clouds, superpoints per cloud)
    "`synthetic` preset, batch 4 (8 clouds of 150)": (8, 150),
    "`synthetic-scenes` preset, batch 1 (2 clouds of 400)": (2, 400),
}


def _plain(gse: GeometricStructureEmbedding, rho, alpha):
    """The formula as plain autograd ops (the peer)."""
    angle = gse.proj_a(sinusoidal_embedding(alpha, gse.hidden_dim)).max(dim=-2)[0]
    return gse.proj_d(sinusoidal_embedding(rho, gse.hidden_dim)) + angle


def measure(method: str, S: int, n: int, device: torch.device, repeats: int) -> dict:
    torch.manual_seed(0)
    gse = GeometricStructureEmbedding(256, 0.2, 15.0, 3).to(device)
    clouds = torch.rand(S, n, 3, device=device)
    geometry = [embedding_indices(c, angle_knn(c, 3), 0, n, 0.2, 15.0) for c in clouds]
    times = []
    for r in range(repeats + 1):  # the first is a warm-up
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        cuda_sync(device)
        t0 = time.perf_counter()
        outs = [(_plain(gse, *g) if method == "plain" else gse.embed(*g)) for g in geometry]
        sum(o.sum() for o in outs).backward()  # every cloud's graph alive at once, as in training
        del outs
        cuda_sync(device)
        if r:
            times.append(time.perf_counter() - t0)
    peak = torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else peak_rss_mib()
    return {"seconds": statistics.median(times), "peak_mib": peak}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--one", nargs=3, metavar=("METHOD", "S", "N"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    device = torch.device(args.device)
    if args.one:
        method, S, n = args.one
        print(json.dumps(measure(method, int(S), int(n), device, args.repeats)))
        return
    print(
        f"# geometric structure embedding (d 256, k_a 3), forward + backward, {device_label(device)}, "
        f"torch {torch.__version__}"
    )
    print("| case | method | time (s) | peak memory (MiB) |")
    print("|---|---|---:|---:|")
    rows = side_by_side(
        __file__,
        device,
        CASES,
        [("plain", "plain autograd (peer)"), ("node", "one autograd node")],
        ["--repeats", args.repeats],
        lambda method, S, n: measure(method, S, n, device, args.repeats),
    )
    for name, label, row in rows:
        print(f"| {name} | {label} | {row['seconds']:.3f} | {row['peak_mib']:.0f} |", flush=True)


if __name__ == "__main__":
    main()

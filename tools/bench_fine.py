#!/usr/bin/env python
"""Benchmark the fine-level linear transformer (LTM) against explicit softmax attention.

Times ``LinearTransformer`` (d=256, 4 heads, [self, cross] x 3, RoPE) forward passes on random
region features for ``n = base * s`` points per cloud (s = 1, 2, 4 by default) and the same
six-layer stack with explicit softmax attention (``F.scaled_dot_product_attention``, O(n^2)
compute). Linear attention should grow ~2x per doubling, softmax ~4x.

    python tools/bench_fine.py                       # CPU, 1 thread
    python tools/bench_fine.py --device cuda --base 8000
    python tools/bench_fine.py --train               # forward + backward

Not a test; results go to docs/benchmarks.md ("Fine level: linear vs softmax attention").
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as F
from torch import nn

from oaaformer.modules.fine.ltm import LinearTransformer

from measure import cpu_name, cuda_sync


class SoftmaxLayer(nn.Module):
    """The LTM layer with explicit softmax attention instead of linear attention (baseline)."""

    def __init__(self, d: int, h: int):
        super().__init__()
        self.h = h
        self.q, self.k, self.v, self.merge = (nn.Linear(d, d, bias=False) for _ in range(4))
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(2 * d, 2 * d, bias=False), nn.ReLU(), nn.Linear(2 * d, d, bias=False))

    def forward(self, x, m):
        L, S, d = x.shape[0], m.shape[0], x.shape[1]
        q = self.q(x).view(L, self.h, -1).transpose(0, 1)
        k = self.k(m).view(S, self.h, -1).transpose(0, 1)
        v = self.v(m).view(S, self.h, -1).transpose(0, 1)
        out = F.scaled_dot_product_attention(q, k, v).transpose(0, 1).reshape(L, d)
        msg = self.norm1(self.merge(out))
        return x + self.norm2(self.mlp(torch.cat([x, msg], 1)))


class SoftmaxTransformer(nn.Module):
    def __init__(self, d: int, h: int, blocks):
        super().__init__()
        self.blocks = list(blocks)
        self.layers = nn.ModuleList(SoftmaxLayer(d, h) for _ in self.blocks)

    def forward(self, ref, src, ref_points=None, src_points=None):
        for b, layer in zip(self.blocks, self.layers):
            if b == "self":
                ref, src = layer(ref, ref), layer(src, src)
            else:
                ref = layer(ref, src)
                src = layer(src, ref)
        return ref, src


def time_model(model, n, d, device, repeats, train, dtype=torch.float32):
    g = torch.Generator().manual_seed(n)
    ref = torch.randn(n, d, generator=g).to(device, dtype)
    src = torch.randn(n, d, generator=g).to(device, dtype)
    rp = (torch.rand(n, 3, generator=g) * 3.0).to(device, dtype)  # a ~3 m region
    sp = (torch.rand(n, 3, generator=g) * 3.0).to(device, dtype)
    if train:
        ref.requires_grad_(True)
        src.requires_grad_(True)

    def step():
        if train:
            r, s = model(ref, src, rp, sp)
            (r.sum() + s.sum()).backward()
        else:
            with torch.no_grad():
                model(ref, src, rp, sp)

    step()  # warm-up
    cuda_sync(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    # On CPU, process CPU time (single thread by default) is robust to other jobs sharing the
    # cores; on CUDA, wall time after synchronisation.
    clock = time.perf_counter if device.type == "cuda" else time.process_time
    times = []
    for _ in range(repeats):
        cuda_sync(device)
        t0 = clock()
        step()
        cuda_sync(device)
        times.append(clock() - t0)
    peak = torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else float("nan")
    return statistics.median(times), peak


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    ap.add_argument("--base", type=int, default=2000, help="points per cloud at scale 1")
    ap.add_argument("--scales", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--d", type=int, default=256)
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--pe", default="rope", choices=["rope", "absolute", "none"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1, help="CPU threads (shared machines: keep low)")
    ap.add_argument("--train", action="store_true", help="time forward + backward")
    ap.add_argument("--no-softmax", action="store_true", help="skip the softmax baseline")
    args = ap.parse_args(argv)

    from oaaformer.device import resolve_device

    device = resolve_device(args.device, "bench_fine", SystemExit, flag="--device")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    blocks = ["self", "cross"] * 3
    ltm = LinearTransformer(d=args.d, num_heads=args.heads, blocks=blocks, pe=args.pe, pe_scale=0.05).to(device)
    soft = SoftmaxTransformer(args.d, args.heads, blocks).to(device)
    ltm.train(args.train)
    soft.train(args.train)

    dev_name = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name()
    mode = "forward+backward" if args.train else "forward (no_grad)"
    print(
        f"# LTM d={args.d} h={args.heads} blocks=[self,cross]x3 pe={args.pe}; {mode}; device={device} "
        f"({dev_name}); threads={torch.get_num_threads()}; torch {torch.__version__}; median of {args.repeats}; "
        f"{'wall' if device.type == 'cuda' else 'process CPU'} time"
    )
    print(
        "| points/cloud | linear (ms) | x vs 1x | softmax (ms) | x vs 1x | softmax/linear |"
        + (" linear peak MiB | softmax peak MiB |" if device.type == "cuda" else "")
    )
    print("|---:|---:|---:|---:|---:|---:|" + ("---:|---:|" if device.type == "cuda" else ""))
    base_lin = base_soft = None
    for s in args.scales:
        n = args.base * s
        t_lin, m_lin = time_model(ltm, n, args.d, device, args.repeats, args.train)
        if args.no_softmax:
            t_soft, m_soft = float("nan"), float("nan")
        else:
            t_soft, m_soft = time_model(soft, n, args.d, device, args.repeats, args.train)
        base_lin = base_lin or t_lin
        base_soft = base_soft or t_soft
        if args.no_softmax:
            soft_cols = "- | - | - |"
        else:
            soft_cols = f"{t_soft * 1e3:.1f} | {t_soft / base_soft:.2f} | {t_soft / t_lin:.2f} |"
        row = f"| {n} | {t_lin * 1e3:.1f} | {t_lin / base_lin:.2f} | " + soft_cols
        if device.type == "cuda":
            row += f" {m_lin:.0f} | " + ("- |" if args.no_softmax else f"{m_soft:.0f} |")
        print(row, flush=True)


if __name__ == "__main__":
    main()

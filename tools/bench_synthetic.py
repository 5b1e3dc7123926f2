"""Benchmark of the built-in synthetic data: generation speed, overlap and point counts.

    OMP_NUM_THREADS=1 python tools/bench_synthetic.py --objects 1000 --scenes 200
    python tools/bench_synthetic.py --loader-workers 2 8 --loader-pairs 40

Single-process numbers are per core (one item after another in this process, the eval-set
pairs of ``benchmark_dataset``). ``--loader-workers N`` also measures pairs/s through a
``DataLoader`` with N workers on the training streams (``loader-pairs`` per worker). CPU time
(``time.process_time``) is also reported, since wall time is unreliable on a shared machine.
Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np


def _stats(x) -> str:
    x = np.asarray(x, dtype=np.float64)
    return f"{x.mean():.3f} / {x.min():.3f} / {x.max():.3f}"


def bench_set(name: str, n: int) -> dict:
    from oaaformer.data.synthetic import benchmark_dataset

    ds = benchmark_dataset(name)
    n = min(n, len(ds))
    ov, npts, times, cpu = [], [], [], []
    for i in range(n):
        t0, c0 = time.perf_counter(), time.process_time()
        it = ds[i]
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        ov.append(it["overlap"])
        npts += [len(it["src_points"]), len(it["ref_points"])]
    t = np.asarray(times)
    return {
        "name": name,
        "pairs": n,
        "pairs_per_s": n / t.sum(),
        "cpu_pairs_per_s": n / np.sum(cpu),
        "ms_mean": 1e3 * t.mean(),
        "ms_p95": 1e3 * np.percentile(t, 95),
        "ms_max": 1e3 * t.max(),
        "overlap": _stats(ov),
        "overlap_p10_p50_p90": " / ".join(f"{v:.3f}" for v in np.percentile(ov, [10, 50, 90])),
        "points": f"{np.mean(npts):.0f} / {np.min(npts)} / {np.max(npts)}",
    }


def bench_loader(kind: str, workers: int, n: int) -> float:
    from torch.utils.data import DataLoader

    from oaaformer.data.synthetic import SyntheticPairs

    ds = SyntheticPairs(kind, "normal" if kind == "objects" else "all", num_pairs=n, seed=123)
    loader = DataLoader(ds, batch_size=1, num_workers=workers, collate_fn=lambda b: b[0])
    it = iter(loader)
    next(it)  # workers started, first item out
    t0 = time.perf_counter()
    count = sum(1 for _ in it)
    return count / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", type=int, default=200, help="pairs per object eval set")
    p.add_argument("--scenes", type=int, default=40, help="pairs per scene eval set")
    p.add_argument("--loader-workers", type=int, nargs="*", default=[], help="worker counts to measure")
    p.add_argument("--loader-pairs", type=int, default=40)
    args = p.parse_args()
    print(
        f"host: {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}"
    )
    print(
        "| set | pairs | pairs/s (wall) | pairs/s (CPU time) | ms mean / p95 / max (wall) | "
        "overlap mean / min / max | overlap p10 / p50 / p90 | points mean / min / max |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, n in (
        ("synthetic", args.objects),
        ("synthetic-lo", args.objects),
        ("synthetic-scenes", args.scenes),
        ("synthetic-scenes-lo", args.scenes),
    ):
        if n <= 0:
            continue
        r = bench_set(name, n)
        print(
            f"| {r['name']} | {r['pairs']} | {r['pairs_per_s']:.1f} | {r['cpu_pairs_per_s']:.1f} | "
            f"{r['ms_mean']:.0f} / {r['ms_p95']:.0f} / "
            f"{r['ms_max']:.0f} | {r['overlap']} | {r['overlap_p10_p50_p90']} | {r['points']} |",
            flush=True,
        )
    for workers in args.loader_workers:
        for kind in ("objects", "scenes"):
            rate = bench_loader(kind, workers, args.loader_pairs * max(workers, 1))
            print(f"DataLoader {kind} (train stream), {workers} workers: {rate:.1f} pairs/s", flush=True)


if __name__ == "__main__":
    main()

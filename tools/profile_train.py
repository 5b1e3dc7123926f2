#!/usr/bin/env python
"""Where a training step's time goes (for the GPU runs): input wait vs compute, GPU busy time vs
wall time, and the ops with the most host and device time.

    python tools/profile_train.py --config synthetic --batch-size 4 --device cuda --workers 7
    python tools/profile_train.py --config tiny --device cpu --steps 4        # smoke run

Prints a summary (seconds per step, the fraction spent waiting for the DataLoader, the fraction
of wall time the GPU was busy, aten ops per step) and the profiler's top-15 tables. Not a test.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="synthetic")
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda when available)")
    ap.add_argument("--workers", type=int, default=4)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("overrides", nargs="*")
    a = ap.parse_args()
    from oaaformer.device import resolve_device

    a.device = str(resolve_device(a.device, "profile_train", SystemExit, flag="--device"))

    from torch.profiler import ProfilerActivity, profile

    from oaaformer.config import apply_overrides, load_config
    from oaaformer.engine.trainer import Trainer

    overrides = list(a.overrides) + [f"train.num_workers={a.workers}"]
    if a.batch_size:
        overrides.append(f"train.batch_size={a.batch_size}")
    cfg = apply_overrides(load_config(a.config), overrides)
    cuda = a.device.startswith("cuda")
    with tempfile.TemporaryDirectory() as run:
        trainer = Trainer(cfg, run, device=a.device, progress=False)
        loader = iter(trainer._loader(trainer.train_dataset, trainer.sampler, cfg.train.batch_size, a.workers))

        def sync():
            if cuda:
                torch.cuda.synchronize()

        for _ in range(a.warmup):
            trainer.train_step(next(loader))
        sync()
        wait = 0.0
        activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
        with profile(activities=activities) as prof:
            t0 = time.perf_counter()
            for _ in range(a.steps):
                t1 = time.perf_counter()
                batch = next(loader)
                wait += time.perf_counter() - t1
                trainer.train_step(batch)
            sync()
            wall = time.perf_counter() - t0
    events = prof.key_averages()
    aten = sum(e.count for e in events if e.key.startswith("aten::"))
    print(f"# {a.config}, batch {cfg.train.batch_size}, {a.device}, {a.workers} workers, {a.steps} steps")
    print(f"- {wall / a.steps:.3f} s/step, {cfg.train.batch_size * a.steps / wall:.2f} pairs/s")
    print(f"- waiting for the DataLoader: {wait / wall:.1%} of the wall time")
    print(f"- aten ops per step (nested included): {aten / a.steps:.0f}")
    if cuda:
        key = "self_device_time_total" if hasattr(events[0], "self_device_time_total") else "self_cuda_time_total"
        busy = sum(getattr(e, key) for e in events) / 1e6
        print(f"- GPU busy (sum of kernel time): {busy / wall:.1%} of the wall time")
        print(events.table(sort_by=key, row_limit=15))
    print(events.table(sort_by="self_cpu_time_total", row_limit=15))


if __name__ == "__main__":
    main()

#!/usr/bin/env python
"""Training-step throughput of the `3dmatch` preset beside the official GeoTransformer, in one run.

    python tools/bench_train.py --data-root ROOT --scenes 7-scenes-redkitchen --device cuda \
        --reference path/to/GeoTransformer [--arms full geotr official] [--steps 30]

Every arm trains on the same real fragment pairs (pose-derived ground truth, the paper's
augmentation, at most 30,000 points per cloud), collated before the clock starts, batch 1, with
the same neighbour limits: only the model's step (forward, loss, backward, Adam) is timed, one
CUDA synchronisation per step. Arms:

- ``full``: OAAFormer with every module on; ``geotr``: the same code with the three modules off
  (the GeoTransformer configuration); ``official``: the official GeoTransformer 3DMatch experiment
  (its model, loss and collate), built from a local checkout (tools/geotransformer_reference.py).

``--set`` applies config overrides to our arms (e.g. ``train.amp=false``). Prints, per arm, the
median seconds per step, pairs per second, peak GPU memory and the fraction of the wall time the
GPU was busy (kernel time over a profiled window), then our arms' speed-up over the official one.
Not a test.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from oaaformer.device import default_device

sys.path.insert(0, str(Path(__file__).resolve().parent))

ARM_SWITCHES = {
    "full": [],
    "geotr": ["model.soft_matching=false", "model.overlap_detection=false", "model.linear_transformer=false"],
}


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data-root", required=True, help="3DMatch root (Predator or GeoTransformer layout)")
    ap.add_argument("--scenes", nargs="+", required=True, help="scenes whose pairs are used")
    ap.add_argument("--pairs", type=int, default=12, help="distinct pairs cycled through (default 12)")
    ap.add_argument("--arms", nargs="+", default=["full", "geotr", "official"], choices=["full", "geotr", "official"])
    ap.add_argument("--reference", default=None, help="official GeoTransformer checkout (arm 'official')")
    ap.add_argument("--device", default=default_device())
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--profile-steps", type=int, default=5, help="steps profiled for the GPU busy fraction")
    ap.add_argument("--set", nargs="*", default=[], dest="overrides", help="config overrides for our arms")
    a = ap.parse_args(argv)
    if "official" in a.arms and a.reference is None:
        ap.error("--reference is required for the 'official' arm")
    if a.pairs < 1 or a.steps < 1 or a.warmup < 0:
        ap.error("--pairs and --steps expected >= 1, --warmup >= 0")
    return a


def sample_items(a, cfg):
    """``a.pairs`` augmented training items of the named scenes (deterministic)."""
    from oaaformer.data.threedmatch import ThreeDMatch

    d = cfg.data
    ds = ThreeDMatch(
        a.data_root,
        split="train",
        point_limit=d.point_limit,
        augment=True,
        augment_noise=d.augment_noise,
        scenes=list(a.scenes),
        min_overlap=d.min_overlap,
    )
    picks = np.random.default_rng(0).choice(len(ds), size=min(a.pairs, len(ds)), replace=False)
    return [ds[int(i)] for i in picks]


def our_arm(name, a, items, limits, device):
    from oaaformer.config import apply_overrides, load_config
    from oaaformer.data import collate
    from oaaformer.engine.trainer import move_to_device
    from oaaformer.losses import compute_loss
    from oaaformer.models import build_model

    cfg = apply_overrides(
        load_config("3dmatch"),
        ARM_SWITCHES[name] + list(a.overrides) + [f"backbone.neighbor_limits=[{','.join(map(str, limits))}]"],
    )
    torch.manual_seed(0)
    model = build_model(cfg).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    batches = [move_to_device(collate([it], cfg), device) for it in items]
    amp = cfg.train.amp and device.type == "cuda"

    def step(batch):
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=amp):
            out = model(batch)
        loss = compute_loss(out, batch, cfg)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    label = f"{name}{' bf16' if amp else ''}"
    return label, step, batches, sum(p.numel() for p in model.parameters())


def official_arm(a, items, limits, device):
    from geotransformer_reference import load_reference

    ref = load_reference(a.reference, "3dmatch")
    cfg = ref.make_cfg()
    torch.manual_seed(0)
    model = ref.create_model(cfg).to(device).train()
    loss_fn = ref.OverallLoss(cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    batches = []
    for it in items:
        d = dict(
            ref_points=it["ref_points"].astype(np.float32),
            src_points=it["src_points"].astype(np.float32),
            ref_feats=np.ones((len(it["ref_points"]), 1), np.float32),
            src_feats=np.ones((len(it["src_points"]), 1), np.float32),
            transform=np.asarray(it["transform"], np.float32),
        )
        b = ref.collate([d], cfg, limits)
        batches.append(ref.to_cuda(b) if device.type == "cuda" else b)

    def step(batch):
        out = model(batch)
        loss = loss_fn(out, batch)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return "official GeoTransformer", step, batches, sum(p.numel() for p in model.parameters())


def measure(step, batches, a, device):
    cuda = device.type == "cuda"
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    for k in range(a.warmup):
        step(batches[k % len(batches)])
    sync()
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    times = []
    for k in range(a.steps):
        t0 = time.perf_counter()
        step(batches[k % len(batches)])
        sync()
        times.append(time.perf_counter() - t0)
    peak = torch.cuda.max_memory_allocated() / 2**30 if cuda else float("nan")
    busy = float("nan")
    if cuda and a.profile_steps > 0:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
            t0 = time.perf_counter()
            for k in range(a.profile_steps):
                step(batches[k % len(batches)])
            sync()
            wall = time.perf_counter() - t0
        ev = prof.key_averages()
        key = "self_device_time_total" if hasattr(ev[0], "self_device_time_total") else "self_cuda_time_total"
        busy = sum(getattr(e, key) for e in ev) / 1e6 / wall
    return statistics.median(times), peak, busy


def main(argv=None) -> int:
    a = parse_args(argv)
    device = torch.device(a.device)
    from oaaformer.config import load_config
    from oaaformer.data.calibration import calibrate_neighbor_limits

    base = load_config("3dmatch")
    items = sample_items(a, base)
    limits = calibrate_neighbor_limits(items, base)
    print(
        f"# {len(items)} pairs of {', '.join(a.scenes)}; neighbour limits {limits}; "
        f"{torch.cuda.get_device_name() if device.type == 'cuda' else 'cpu'}; torch {torch.__version__}"
    )
    rows = []
    for arm in a.arms:
        label, step, batches, nparams = (
            official_arm(a, items, limits, device) if arm == "official" else our_arm(arm, a, items, limits, device)
        )
        s, peak, busy = measure(step, batches, a, device)
        rows.append((arm, label, s, peak, busy, nparams))
        del step, batches
        if device.type == "cuda":
            torch.cuda.empty_cache()
        print(
            f"{label:28s} {s * 1e3:8.1f} ms/step  {1 / s:6.2f} pairs/s  peak {peak:5.2f} GiB  "
            f"GPU busy {busy:5.1%}  params {nparams / 1e6:.2f} M",
            flush=True,
        )
    official = next((r for r in rows if r[0] == "official"), None)
    if official is not None:
        for arm, label, s, *_ in rows:
            if arm != "official":
                print(f"{label}: {official[2] / s:.2f}x the official pairs/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python
"""Benchmark the OAAFormer network: parameters, per-stage forward time and peak memory on
a 3DMatch-size pair, fine-stage scaling with the overlap region, and large inputs.

Sections (each prints a markdown table):

1. ``params``  - parameter count per preset (and the ablation variants of ``--config``).
2. ``pair``    - eval forward on a real 3DMatch pair (default: redkitchen 0/5, ~19k points per
   fragment), split by stage: input preparation (``collate``, CPU C++ ops), backbone, coarse
   (partition, coarse transformer, ODM, SMM), fine (region, LTM, patches, Sinkhorn, hard
   matching), estimator (``cfg.pose.method``). Time = median of ``--repeats``; peak memory = CUDA
   max allocated per stage, or on CPU the resident-set high-water above the pre-forward level
   (sampled every ms, so it includes allocator caching).
3. ``scaling`` - the model's fine stage on the pair tiled 1x / 2x / 4x (copies placed 50 m apart,
   so the overlap region, the coarse matches and every fine tensor grow exactly k times); as the
   random weights predict no real overlap, the region is the GT overlap (the overlap labels, paper Eq. 13) and
   the coarse matches are the ``--coarse`` best GT matches, i.e. what a trained model selects.
   Fine-stage time should grow linearly.
4. ``large``   - forward on the pair densified to ``--large`` points per cloud (jittered resampling,
   level 1 is not subsampled) and on ``--tiles`` copies of the pair side by side (t times the
   superpoints) to check that 60-100k-point inputs and large scenes run in bounded memory.

Weights are random (``torch.manual_seed(0)``): timings are representative, matches are not.

    python tools/bench_model.py                                  # CPU, all sections
    python tools/bench_model.py --device cuda --threads 8        # e.g. on an H100
    python tools/bench_model.py --sections pair scaling --repeats 5

Not a test; results go to docs/benchmarks.md ("## Network").
"""

from __future__ import annotations

import argparse
import os
import statistics
import threading
import time
from pathlib import Path

import numpy as np
import torch

import oaaformer
from oaaformer.config import available_presets
from oaaformer.data import collate
from oaaformer.modules.partition import Partition
from oaaformer.registration.estimate import ESTIMATORS

from measure import cpu_name, cuda_sync
from sample_data import data_root, read_real_pair

DEFAULT_PAIR = data_root() / "3dmatch" / "pairs" / "regtr_redkitchen_0_5"
GEOTR_LIMITS = [38, 36, 36, 38]  # GeoTransformer's 3DMatch demo limits
STAGES = ("input", "backbone", "coarse", "fine", "estimator")


class RSSSampler:
    """Resident set size sampled every ``period`` s in a thread: ``[(perf_counter, bytes)]``."""

    def __init__(self, period=1e-3):
        self.period, self.samples, self._stop = period, [], threading.Event()
        self._page = os.sysconf("SC_PAGE_SIZE")

    def rss(self) -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * self._page

    def _run(self):
        while not self._stop.is_set():
            self.samples.append((time.perf_counter(), self.rss()))
            time.sleep(self.period)

    def __enter__(self):
        self.base = self.rss()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self.thread.join()

    def peak(self, intervals) -> float:
        vals = [r for t, r in self.samples if any(a <= t <= b for a, b in intervals)]
        return float(max(vals) - self.base) if vals else float("nan")


def load_pair(path):
    """A real pair folder (gt.json + .pth fragments), or ``synthetic[:INDEX]`` for a built-in
    3DMatch-scale synthetic scene pair (for machines without ../shared/data)."""
    if str(path).startswith("synthetic"):
        from oaaformer.data import SyntheticPairs

        index = int(str(path).split(":")[1]) if ":" in str(path) else 0
        it = SyntheticPairs(kind="scenes", num_pairs=index + 1, seed=0, split="test")[index]
        return {
            "src_points": it["src_points"],
            "ref_points": it["ref_points"],
            "transform": it["transform"],
            "name": f"synthetic scene {index}",
        }
    pair = read_real_pair(Path(path))
    return {
        "src_points": pair["src_points"].astype(np.float32),
        "ref_points": pair["ref_points"].astype(np.float32),
        "transform": pair["transform"],
        "name": pair["name"],
    }


def build(cfg, device):
    torch.manual_seed(0)
    return oaaformer.build_model(cfg).to(device).eval()


# ---------------------------------------------------------------------------------------- sections
def section_params(args):
    print("\n### Parameters per config\n")
    print("| config | total | backbone | coarse transformer | overlap head | LTM | OT |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    rows = [(name, ()) for name in available_presets()]
    rows += [
        (
            f"{args.config} GeoTr (all modules off)",
            ("model.soft_matching=false", "model.overlap_detection=false", "model.linear_transformer=false"),
        ),
        (f"{args.config} MLP overlap head", ("model.overlap_head=mlp",)),
        (f"{args.config} absolute PE", ("model.position_embedding=absolute",)),
    ]
    for label, ov in rows:
        name = label.split()[0]
        model = oaaformer.build_model(oaaformer.load_config(name, *ov))

        def count(m):
            return sum(p.numel() for p in m.parameters()) if m is not None else 0

        print(
            f"| {label} | {count(model):,} | {count(model.backbone):,} | {count(model.transformer):,} | "
            f"{count(model.overlap_head):,} | {count(model.ltm):,} | {count(model.optimal_transport):,} |"
        )


def run_forward(model, item, cfg, device, repeats, label):
    """Median stage times and peaks of ``repeats`` eval forwards (after one warm-up)."""
    # CPU: process CPU time (robust to other jobs on shared cores; equals wall time when the
    # process has its cores to itself and runs one thread); CUDA: wall time after synchronisation.
    key = "cpu_s" if device.type == "cpu" else "time_s"
    clock = time.process_time if device.type == "cpu" else time.perf_counter
    times = {s: [] for s in STAGES}
    peaks = {s: [] for s in STAGES}
    totals, info = [], {}
    model.profile_stages = True
    for r in range(repeats + 1):
        t0 = clock()
        batch = collate([item], cfg)
        t_in = clock() - t0
        model.stage_stats = {}
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        sampler = RSSSampler() if device.type == "cpu" else None
        cuda_sync(device)
        t1 = clock()
        if sampler:
            with sampler, torch.no_grad():
                out = model(batch)
        else:
            with torch.no_grad():
                out = model(batch)
        cuda_sync(device)
        t_total = clock() - t1
        if r == 0:
            continue  # warm-up
        times["input"].append(t_in)
        peaks["input"].append(float("nan"))
        for s in STAGES[1:]:
            st = model.stage_stats.get(s, {key: float("nan"), "peak_bytes": float("nan"), "intervals": []})
            times[s].append(st[key])
            peaks[s].append(st["peak_bytes"] if device.type == "cuda" else sampler.peak(st["intervals"]))
        totals.append(t_total)
        info = {
            "levels": [int(x.sum()) for x in batch["lengths"]],
            "superpoints": (out["ref_points_c"].shape[0], out["src_points_c"].shape[0]),
            "coarse": int(out["coarse_matches"].shape[0]),
            "fallback": bool(out["coarse_fallback"]),
            "region": (int(out["ref_region"].numel()), int(out["src_region"].numel())) if "ref_region" in out else None,
            "corr": int(out["corr_scores"].shape[0]),
            "peak_total": (
                torch.cuda.max_memory_allocated(device)
                if device.type == "cuda"
                else max(r for _, r in sampler.samples) - sampler.base
            ),
        }
    model.profile_stages = False
    med = {s: statistics.median(times[s]) for s in STAGES}
    pk = {s: float(np.nanmax(peaks[s])) if not all(np.isnan(peaks[s])) else float("nan") for s in STAGES}
    return med, pk, statistics.median(totals), info


def print_stage_table(results, device):
    mem = "peak CUDA alloc (MiB)" if device.type == "cuda" else "peak RSS above start (MiB)"
    print(f"| input | stage | time (ms) | {mem} |")
    print("|---|---|---:|---:|")
    for label, (med, pk, total, info) in results:
        for s in STAGES:
            p = "-" if np.isnan(pk[s]) else f"{pk[s] / 2**20:.0f}"
            print(f"| {label} | {s} | {med[s] * 1e3:.1f} | {p} |")
        print(
            f"| {label} | **forward total** (excl. input) | **{total * 1e3:.1f}** | "
            f"**{info['peak_total'] / 2**20:.0f}** |"
        )
    print()
    for label, (_, _, _, info) in results:
        print(
            f"- {label}: points per level {info['levels']}, superpoints {info['superpoints']}, "
            f"coarse matches {info['coarse']} (fallback {info['fallback']}), LTM region {info['region']}, "
            f"correspondences {info['corr']}"
        )


def section_pair(args, cfg, device, item):
    print(
        f"\n### 3DMatch pair forward ({item['name']}, {len(item['ref_points'])} + {len(item['src_points'])} "
        f"points), config {args.config}, estimator {cfg.pose.method}\n"
    )
    results = []
    variants = [("OAAFormer", ())]
    if not args.no_geotr:
        variants.append(
            (
                "GeoTr (all off)",
                ("model.soft_matching=false", "model.overlap_detection=false", "model.linear_transformer=false"),
            )
        )
    for label, ov in variants:
        c = oaaformer.config.apply_overrides(cfg, ov)
        results.append((label, run_forward(build(c, device), item, c, device, args.repeats, label)))
    print_stage_table(results, device)


def tile_state(out, parts, overlaps, feats, k, offset=50.0):
    """The fine-stage inputs of one pair repeated ``k`` times, copies ``offset`` m apart in x."""
    ref_part, src_part = parts
    new = {}
    shift = lambda p, i: p + p.new_tensor([offset * i, 0.0, 0.0])  # noqa: E731
    for side, part in (("ref", ref_part), ("src", src_part)):
        pts = out[f"{side}_points_f"]
        m = pts.shape[0]
        new[f"{side}_points_f"] = torch.cat([shift(pts, i) for i in range(k)])
        idx = torch.cat(
            [
                torch.where(part.patch_mask, part.patch_idx + i * m, torch.full_like(part.patch_idx, k * m))
                for i in range(k)
            ]
        )
        new[f"{side}_part"] = Partition(
            part.point_to_node.repeat(k), part.node_masks.repeat(k), idx, part.patch_mask.repeat(k, 1)
        )
    a, b = out["ref_points_c"].shape[0], out["src_points_c"].shape[0]
    cm = out["coarse_matches"]
    new["coarse_matches"] = torch.cat([cm + cm.new_tensor([i * a, i * b]) for i in range(k)])
    ro, so = overlaps
    rf, sf = feats
    return (
        new,
        (None if ro is None else ro.repeat(k)),
        (None if so is None else so.repeat(k)),
        rf.repeat(k, 1),
        sf.repeat(k, 1),
    )


def section_scaling(args, cfg, device, item):
    print(
        "\n### Fine stage vs overlap-region size (the pair's GT overlap region and best GT coarse matches, "
        "tiled k times)\n"
    )
    model = build(cfg, device)
    batch = model._to_device(collate([item], cfg))
    with torch.no_grad():
        fc, ff = model.backbone(
            batch["features"],
            batch["points"],
            batch["neighbors"],
            batch["subsampling"],
            batch["upsampling"],
            [None] * len(batch["points"]),
            1,
        )
        lc, lf = batch["lengths"][-1], batch["lengths"][cfg.fine.fine_level - 1]
        pc, pf = batch["points"][-1], batch["points"][cfg.fine.fine_level - 1]
        out = {
            "ref_points_c": pc[: lc[0]],
            "src_points_c": pc[lc[0] :],
            "ref_points_f": pf[: lf[0]],
            "src_points_f": pf[lf[0] :],
        }
        rp, sp, gt, ro, so = model._coarse_stage(out, fc[: lc[0]], fc[lc[0] :], batch["transform"][0])
    # random weights predict no meaningful overlap: stand in for a trained model with the GT
    # overlap labels (region = the true overlap patches) and the best GT coarse matches
    ro, so = out["ref_overlap_labels"], out["src_overlap_labels"]
    keep = gt.overlaps > cfg.coarse_matching.overlap_threshold
    order = torch.argsort(gt.overlaps[keep], descending=True)[: args.coarse]
    out["coarse_matches"] = gt.indices[keep][order]
    print("| k | region points (ref + src) | coarse matches | fine stage (ms) | x vs 1x | LTM only (ms) | x vs 1x |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    base = base_ltm = None
    for k in args.scales:
        st, ro_k, so_k, rf_k, sf_k = tile_state(out, (rp, sp), (ro, so), (ff[: lf[0]], ff[lf[0] :]), k)
        o = {
            "ref_points_f": st["ref_points_f"],
            "src_points_f": st["src_points_f"],
            "coarse_matches": st["coarse_matches"],
        }
        ts, tl = [], []
        clock = time.process_time if device.type == "cpu" else time.perf_counter
        for r in range(args.repeats + 1):
            o2 = dict(o)
            cuda_sync(device)
            t0 = clock()
            with torch.no_grad():
                model._fine_level(o2, st["ref_part"], st["src_part"], None, ro_k, so_k, rf_k, sf_k)
            cuda_sync(device)
            t1 = clock()
            with torch.no_grad():
                model.ltm(
                    rf_k[o2["ref_region"]],
                    sf_k[o2["src_region"]],
                    st["ref_points_f"][o2["ref_region"]],
                    st["src_points_f"][o2["src_region"]],
                )
            cuda_sync(device)
            if r:
                ts.append(t1 - t0)
                tl.append(clock() - t1)
        t, t_ltm = statistics.median(ts), statistics.median(tl)
        base, base_ltm = base or t, base_ltm or t_ltm
        reg = o2["ref_region"].numel() + o2["src_region"].numel()
        print(
            f"| {k} | {reg} | {o2['coarse_matches'].shape[0]} | {t * 1e3:.1f} | {t / base:.2f} | "
            f"{t_ltm * 1e3:.1f} | {t_ltm / base_ltm:.2f} |",
            flush=True,
        )


def densify(points: np.ndarray, n: int, rng, sigma=0.005) -> np.ndarray:
    idx = rng.integers(0, len(points), n)
    return (points[idx] + rng.normal(0, sigma, (n, 3))).astype(np.float32)


def section_large(args, cfg, device, item):
    print("\n### Large inputs (fragments densified to N points per cloud, 5 mm jitter)\n")
    rng = np.random.default_rng(0)
    model = build(cfg, device)
    results = []
    for n in args.large:
        big = dict(item, ref_points=densify(item["ref_points"], n, rng), src_points=densify(item["src_points"], n, rng))
        results.append((f"{n // 1000}k/cloud", run_forward(model, big, cfg, device, 1, str(n))))
    for t in args.tiles:
        # a t-times larger scene: copies of both fragments 10 m apart (superpoints grow t times,
        # so the (n, n) coarse level is recomputed block by block instead of cached)
        def tile(p, copies=t):
            return np.concatenate([p + np.array([10.0 * i, 0, 0], np.float32) for i in range(copies)])

        big = dict(item, ref_points=tile(item["ref_points"]), src_points=tile(item["src_points"]))
        results.append((f"{t} tiles", run_forward(model, big, cfg, device, 1, f"tiles{t}")))
    print_stage_table(results, device)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    ap.add_argument("--config", default="3dmatch")
    ap.add_argument(
        "--pair", default=str(DEFAULT_PAIR), help="folder with gt.json and the two .pth fragments, or synthetic[:INDEX]"
    )
    ap.add_argument("--estimator", default=None, choices=ESTIMATORS, help="default: the config's pose.method")
    ap.add_argument("--neighbor-limits", type=int, nargs="+", default=GEOTR_LIMITS)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads (default: 1 on CPU so that CPU time = uncontended time; torch's default on CUDA)",
    )
    ap.add_argument("--scales", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--tiles", type=int, nargs="*", default=[4], help="large section: scenes tiled t times")
    ap.add_argument("--coarse", type=int, default=256, help="coarse matches per tile in the scaling section")
    ap.add_argument("--large", type=int, nargs="*", default=[60000, 100000])
    ap.add_argument("--no-geotr", action="store_true", help="skip the GeoTr-baseline row of the pair section")
    ap.add_argument(
        "--sections",
        nargs="+",
        default=["params", "pair", "scaling", "large"],
        choices=["params", "pair", "scaling", "large"],
    )
    args = ap.parse_args(argv)
    from oaaformer.device import resolve_device

    device = resolve_device(args.device, "bench_model", SystemExit, flag="--device")
    if args.threads or device.type == "cpu":
        torch.set_num_threads(args.threads or 1)
        from oaaformer.ops import set_num_threads

        set_num_threads(args.threads or 1)  # the C++ input preparation too
    overrides = [f"backbone.neighbor_limits={list(args.neighbor_limits)}"]
    if args.estimator:
        overrides.append(f"pose.method={args.estimator}")
    cfg = oaaformer.load_config(args.config, *overrides)
    dev_name = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name()
    clock = "process CPU time" if device.type == "cpu" else "wall time after CUDA synchronisation"
    print(
        f"# bench_model: device={device} ({dev_name}), threads={torch.get_num_threads()}, {clock}, "
        f"torch {torch.__version__}, "
        f"config={args.config}, neighbor_limits={args.neighbor_limits}, load average {os.getloadavg()[0]:.1f}"
    )
    if "params" in args.sections:
        section_params(args)
    pair = args.pair
    if not pair.startswith("synthetic") and not Path(pair).is_dir():
        print(f"# {pair} not found (no ../shared/data here): using the built-in synthetic scene pair 1")
        pair = "synthetic:1"
    item = load_pair(pair) if set(args.sections) & {"pair", "scaling", "large"} else None
    if "pair" in args.sections:
        section_pair(args, cfg, device, item)
    if "scaling" in args.sections:
        section_scaling(args, cfg, device, item)
    if "large" in args.sections:
        section_large(args, cfg, device, item)


if __name__ == "__main__":
    main()

#!/usr/bin/env python
"""Benchmark of the robust pose estimators: FSR vs Open3D RANSAC-50k (plain and with
correspondence checkers) vs weighted SVD, side by side on the same correspondences.

Synthetic-outlier part, on the real fragment pair 3dmatch/pairs/regtr_redkitchen_0_5
(cloud_bin_5 = source, cloud_bin_0 = target, gt.json T_source_to_target):
  * inliers: source points of the overlap region (GT-aligned target neighbour within 5 cm)
    matched to their ground-truth position + N(0, 1 cm) per axis;
  * outliers: a random source point matched to a random target point;
  * N = 250, 1000, 2500, 5000 x inlier ratio 5, 10, 30, 60 %, --draws draws per cell (the
    plain RANSAC-50k peer uses --plain-draws-large draws where it runs all 50k iterations:
    N >= 2500 and ratio <= 10 %);
  * noisy scores: inliers ~ Beta(3, 2) (mean 0.6), outliers ~ Beta(2, 3) (mean 0.4),
    overlapping ranges. FSR runs with these scores and with none; the weighted SVD uses the
    paper's protocol (top 250 by score, weighted by the scores); RANSAC ignores scores.
  * success: RMSE of the estimate against the ground truth over all source-fragment points
    < 0.2 m; the time is the wall time of the estimator call (median over the draws).

Real part: FPFH correspondences (oaaformer.registration.fpfh_correspondences, mutual nearest
neighbours) on the three pairs in 3dmatch/pairs at 2.5 cm and 5 cm voxels; FSR (FPFH features,
no scores; and no features) vs RANSAC-50k plain and with checkers (--real-seeds seeds each).

Estimator settings: FSR with its defaults (tau_a = 0.1 m); RANSAC: Open3D
registration_ransac_based_on_correspondence, max correspondence distance 0.05 m, ransac_n 3,
RANSACConvergenceCriteria(50000, 0.999); the checker variant adds
CorrespondenceCheckerBasedOnEdgeLength(0.9) and CorrespondenceCheckerBasedOnDistance(0.05).

Usage:  python tools/bench_estimators.py --json bench.json --md bench.md   (~15 min, 2 cores)
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from oaaformer.registration import fpfh_correspondences, fsr, ransac, weighted_svd  # noqa: E402

from measure import cpu_name  # noqa: E402
from sample_data import data_root, read_real_pair  # noqa: E402

PAIRS = ("regtr_redkitchen_0_5", "teaser_fullres_redkitchen_0_4", "predator_demo_redkitchen_21_34")
SIZES = (250, 1000, 2500, 5000)
RATIOS = (0.05, 0.10, 0.30, 0.60)
METHODS = ("fsr", "fsr_noscore", "ransac50k", "ransac_chk", "wsvd")
LABELS = {
    "fsr": "FSR (noisy scores)",
    "fsr_noscore": "FSR (no scores)",
    "ransac50k": "RANSAC-50k plain",
    "ransac_chk": "RANSAC checkers",
    "wsvd": "weighted SVD (top-250)",
    "fsr_feat": "FSR (FPFH feats)",
    "fsr_nofeat": "FSR (no feats)",
}
RANSAC_DIST = 0.05


def load_pair(name: str):
    """``(src (N,3), ref (M,3), T_source_to_target (4,4))`` float64 of a real pair folder."""
    pair = read_real_pair(data_root() / "3dmatch" / "pairs" / name)
    return pair["src_points"], pair["ref_points"], pair["transform"]


def apply(T, p):
    return p @ T[:3, :3].T + T[:3, 3]


def rmse(T_est, T_gt, pts) -> float:
    return float(np.sqrt(((apply(T_est, pts) - apply(T_gt, pts)) ** 2).sum(1).mean()))


def timed(fn):
    """(result, wall seconds, process CPU seconds: all threads, robust to other jobs)."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0


def transform_of(estimator, *args, **kwargs):
    """A callable for :func:`timed`: ``estimator(*args, **kwargs).transform``, the arguments bound now."""
    return lambda: estimator(*args, **kwargs).transform


def make_draw(rng, src_pts, ref_pts, overlap_idx, T, n, ratio):
    ni = int(round(n * ratio))
    inl = rng.choice(overlap_idx, ni, replace=False)
    out = rng.choice(len(src_pts), n - ni, replace=False)
    src = np.concatenate([src_pts[inl], src_pts[out]])
    ref = np.concatenate(
        [apply(T, src_pts[inl]) + rng.normal(0, 0.01, (ni, 3)), ref_pts[rng.choice(len(ref_pts), n - ni)]]
    )
    is_in = np.arange(n) < ni
    scores = np.where(is_in, rng.beta(3, 2, n), rng.beta(2, 3, n))
    perm = rng.permutation(n)  # estimators must not see the inliers first
    return src[perm], ref[perm], scores[perm]


def run_method(method, src, ref, scores, seed):
    if method == "fsr":
        return timed(lambda: fsr(src, ref, scores).transform)
    if method == "fsr_noscore":
        return timed(lambda: fsr(src, ref).transform)
    if method == "ransac50k":
        return timed(lambda: ransac(src, ref, RANSAC_DIST, 50000, 0.999, seed=seed).transform)
    if method == "ransac_chk":
        return timed(lambda: ransac(src, ref, RANSAC_DIST, 50000, 0.999, seed=seed, checkers=True).transform)
    if method == "wsvd":

        def run():
            top = np.argsort(-scores, kind="stable")[:250]
            return weighted_svd(src[top], ref[top], scores[top])

        return timed(run)
    raise ValueError(method)


def synthetic_part(args, log):
    from scipy.spatial import cKDTree

    src_pts, ref_pts, T = load_pair("regtr_redkitchen_0_5")
    d, _ = cKDTree(ref_pts).query(apply(T, src_pts))
    overlap_idx = np.flatnonzero(d < 0.05)
    log(
        f"fragment: {len(src_pts)} source / {len(ref_pts)} target points, "
        f"{len(overlap_idx)} source points in the overlap"
    )
    records = []
    for n in args.sizes:
        for ratio in args.ratios:
            plain_draws = args.plain_draws_large if (n >= 2500 and ratio <= 0.10) else args.draws
            for draw in range(args.draws):
                rng = np.random.default_rng([n, int(round(ratio * 100)), draw])
                src, ref, scores = make_draw(rng, src_pts, ref_pts, overlap_idx, T, n, ratio)
                for method in args.methods:
                    if method == "ransac50k" and draw >= plain_draws:
                        continue
                    T_est, dt, ct = run_method(method, src, ref, scores, seed=draw)
                    e = rmse(T_est, T, src_pts)
                    records.append(
                        dict(
                            n=n,
                            ratio=ratio,
                            draw=draw,
                            method=method,
                            time_s=dt,
                            cpu_s=ct,
                            rmse=e,
                            success=bool(e < 0.2),
                        )
                    )
            cell = [r for r in records if r["n"] == n and r["ratio"] == ratio]
            log(
                f"N={n} ratio={ratio:.2f}: "
                + ", ".join(
                    f"{m} {np.mean([r['success'] for r in cell if r['method'] == m]):.2f}/"
                    f"{1e3 * np.median([r['time_s'] for r in cell if r['method'] == m]):.1f}ms"
                    for m in args.methods
                )
            )
    return records


def real_part(args, log):
    records = []
    for name in PAIRS:
        src_pts, ref_pts, T = load_pair(name)
        for voxel in args.voxels:
            (src_c, ref_c, sf, rf), t_fpfh, _ = timed(functools.partial(fpfh_correspondences, src_pts, ref_pts, voxel))
            ir = float((np.linalg.norm(apply(T, src_c) - ref_c, axis=1) < 0.1).mean())
            base = dict(pair=name, voxel=voxel, num_corr=len(src_c), inlier_ratio=ir, fpfh_time_s=t_fpfh)
            runs = [
                ("fsr_feat", 0, transform_of(fsr, src_c, ref_c, None, sf, rf)),
                ("fsr_nofeat", 0, transform_of(fsr, src_c, ref_c)),
            ]
            for seed in range(args.real_seeds):
                ransac_args = (ransac, src_c, ref_c, RANSAC_DIST, 50000, 0.999)
                if seed < args.real_plain_seeds:
                    runs.append(("ransac50k", seed, transform_of(*ransac_args, seed=seed)))
                runs.append(("ransac_chk", seed, transform_of(*ransac_args, seed=seed, checkers=True)))
            for method, seed, fn in runs:
                T_est, dt, ct = timed(fn)
                e = rmse(T_est, T, src_pts)
                records.append(dict(base, method=method, seed=seed, time_s=dt, cpu_s=ct, rmse=e, success=bool(e < 0.2)))
            log(
                f"{name} voxel {voxel}: {len(src_c)} corr, IR {ir:.3f}: "
                + ", ".join(
                    f"{r['method']}:{'ok' if r['success'] else 'FAIL'}/{r['time_s']:.3f}s"
                    for r in records
                    if r["pair"] == name and r["voxel"] == voxel
                )
            )
    return records


def machine() -> str:
    return f"{cpu_name()}, {os.cpu_count()} cores, {platform.system()} {platform.release()}"


def markdown(syn, real, meta) -> str:
    out = []
    if syn:
        methods = [m for m in METHODS if any(r["method"] == m for r in syn)]
        sizes = sorted({r["n"] for r in syn})
        ratios = sorted({r["ratio"] for r in syn})

        def cell(n, ratio, m):
            rs = [r for r in syn if r["n"] == n and r["ratio"] == ratio and r["method"] == m]
            return rs

        out.append(
            "Success rate (RMSE < 0.2 m) / median time per call; draws per cell in "
            "brackets where fewer than the others.\n"
        )
        out.append("| N | inliers | " + " | ".join(LABELS[m] for m in methods) + " |")
        out.append("|---|---|" + "---|" * len(methods))
        full = max(len(cell(sizes[0], ratios[0], methods[0])), 1)
        for n in sizes:
            for ratio in ratios:
                row = []
                for m in methods:
                    rs = cell(n, ratio, m)
                    if not rs:
                        row.append("-")
                        continue
                    sr = np.mean([r["success"] for r in rs])
                    t = np.median([r["time_s"] for r in rs])
                    ts = f"{1e3 * t:.1f} ms" if t < 1 else f"{t:.2f} s"
                    extra = f" [{len(rs)}]" if len(rs) != full else ""
                    row.append(f"{sr:.2f} / {ts}{extra}")
                out.append(f"| {n} | {int(round(100 * ratio))}% | " + " | ".join(row) + " |")
        # targets at N = 5000
        out.append("")
        n = max(sizes)
        tgt = [ratio for ratio in (0.10, 0.30) if ratio in ratios]
        if tgt and all(m in methods for m in ("fsr", "ransac50k", "ransac_chk")):

            def med(m, ratio, key="time_s"):
                return float(np.median([r[key] for r in cell(n, ratio, m)]))

            def rate(m, ratio):
                return float(np.mean([r["success"] for r in cell(n, ratio, m)]))

            fsr_t = sum(med("fsr", r_) for r_ in tgt)
            plain_t = sum(med("ransac50k", r_) for r_ in tgt)
            chk_t = sum(med("ransac_chk", r_) for r_ in tgt)
            out.append(
                f"Targets at N = {n}, inlier ratios {', '.join(f'{int(100 * r)}%' for r in tgt)} "
                f"(sums of the per-cell median times):\n"
            )
            out.append("| quantity | value | target | met |")
            out.append("|---|---|---|---|")
            fsr_c = sum(med("fsr", r_, "cpu_s") for r_ in tgt)
            plain_c = sum(med("ransac50k", r_, "cpu_s") for r_ in tgt)
            chk_c = sum(med("ransac_chk", r_, "cpu_s") for r_ in tgt)
            out.append(f"| FSR time (wall / CPU) | {1e3 * fsr_t:.1f} ms / {1e3 * fsr_c:.1f} ms | | |")
            out.append(
                f"| plain RANSAC-50k / FSR, wall (CPU) | {plain_t / fsr_t:.0f}x "
                f"({plain_c / fsr_c:.0f}x) | >= 100x (aim 300x) | "
                f"{'yes' if plain_t / fsr_t >= 100 else 'NO'} |"
            )
            out.append(
                f"| checker RANSAC / FSR, wall (CPU) | {chk_t / fsr_t:.2f}x "
                f"({chk_c / fsr_c:.2f}x) | >= 1x | {'yes' if chk_t >= fsr_t else 'NO'} |"
            )
            for r_ in sorted(set(ratios) & {0.05, 0.10, 0.30, 0.60}):
                a, b, c = rate("fsr", r_), rate("ransac50k", r_), rate("ransac_chk", r_)
                need = r_ >= 0.10
                ok = a >= b and a >= c
                out.append(
                    f"| success at {int(100 * r_)}%: FSR / plain / checkers | "
                    f"{a:.2f} / {b:.2f} / {c:.2f} | FSR >= both"
                    f"{'' if need else ' (report only)'} | "
                    f"{('yes' if ok else 'NO') if need else ('yes' if ok else 'no')} |"
                )
    if real:
        out.append("")
        out.append(
            "Real pairs, FPFH correspondences (mutual NN); success = RMSE < 0.2 m; "
            "RANSAC: successes over seeds, median time.\n"
        )
        methods = [
            m for m in ("fsr_feat", "fsr_nofeat", "ransac50k", "ransac_chk") if any(r["method"] == m for r in real)
        ]
        out.append("| pair | voxel | #corr | IR | " + " | ".join(LABELS[m] for m in methods) + " |")
        out.append("|---|---|---|---|" + "---|" * len(methods))
        keys = sorted({(r["pair"], r["voxel"]) for r in real}, key=lambda k: (k[1], k[0]))
        totals = {m: [0, 0, 0.0] for m in methods}
        for pair, voxel in keys:
            rs = [r for r in real if r["pair"] == pair and r["voxel"] == voxel]
            row = []
            for m in methods:
                mr = [r for r in rs if r["method"] == m]
                ok = sum(r["success"] for r in mr)
                t = float(np.median([r["time_s"] for r in mr]))
                totals[m][0] += ok / len(mr)
                totals[m][1] += 1
                totals[m][2] += t
                ts = f"{1e3 * t:.1f} ms" if t < 1 else f"{t:.2f} s"
                row.append(f"{ok}/{len(mr)} / {ts}")
            out.append(
                f"| {pair} | {voxel} | {rs[0]['num_corr']} | {rs[0]['inlier_ratio']:.3f} | " + " | ".join(row) + " |"
            )
        out.append(
            "| **registered (expected over seeds) / total time** | | | | "
            + " | ".join(f"{totals[m][0]:.1f} of {totals[m][1]} / {totals[m][2]:.2f} s" for m in methods)
            + " |"
        )
    out.append("")
    out.append(
        f"Machine: {meta['machine']}; load average {meta['load_start']} at the start, "
        f"{meta['load_end']} at the end (shared machine). Command: `{meta['command']}`; "
        f"{meta['duration_min']:.1f} min."
    )
    return "\n".join(out) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--draws", type=int, default=20)
    p.add_argument(
        "--plain-draws-large",
        type=int,
        default=5,
        help="draws of plain RANSAC-50k where it runs all iterations (N>=2500, <=10%%)",
    )
    p.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    p.add_argument("--ratios", type=float, nargs="+", default=list(RATIOS))
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--voxels", type=float, nargs="+", default=[0.025, 0.05])
    p.add_argument("--real-seeds", type=int, default=3, help="RANSAC seeds per real pair")
    p.add_argument(
        "--real-plain-seeds",
        type=int,
        default=2,
        help="seeds of plain RANSAC-50k per real pair (minutes each at low IR)",
    )
    p.add_argument("--no-synthetic", action="store_true")
    p.add_argument("--no-real", action="store_true")
    p.add_argument("--json", type=Path, default=None, help="raw records")
    p.add_argument("--md", type=Path, default=None, help="markdown tables")
    args = p.parse_args(argv)

    def log(msg):
        print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)

    t0 = time.time()
    meta = dict(
        machine=machine(),
        load_start=", ".join(f"{x:.1f}" for x in os.getloadavg()),
        command="python tools/bench_estimators.py " + " ".join(sys.argv[1:] if argv is None else argv),
    )
    log(meta["machine"])
    syn = [] if args.no_synthetic else synthetic_part(args, log)
    real = [] if args.no_real else real_part(args, log)
    meta.update(load_end=", ".join(f"{x:.1f}" for x in os.getloadavg()), duration_min=(time.time() - t0) / 60)
    md = markdown(syn, real, meta)
    print(md)
    if args.json:
        args.json.write_text(json.dumps(dict(meta=meta, synthetic=syn, real=real), indent=1))
    if args.md:
        args.md.write_text(md)


if __name__ == "__main__":
    main()

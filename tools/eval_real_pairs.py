#!/usr/bin/env python3
"""Register the real 3DMatch fragment pairs of ``../shared/data/3dmatch/pairs`` with a model and,
side by side in the same run, with FPFH + RANSAC-50k; print a markdown table.

No ground truth goes into any registration call; it is only used afterwards for the errors.
Success follows the 3DMatch protocol (information-matrix RMSE < 0.2 m with the pair's gt.info
entry) and, for reference, RRE < 15 deg and RTE < 0.3 m. Each row also gives the inlier ratio
of the method's correspondences under the ground truth (10 cm) and the inlier counts under the
true and the estimated pose, which tell a matching failure from an estimator failure.

    python tools/eval_real_pairs.py --weights oaaformer/weights/scenes-tiny.pth --estimators fsr lgr
    python tools/eval_real_pairs.py --weights scenes --no-fpfh          # bundled name, model rows only
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tools"))  # sample_data, also when imported (tests)

from oaaformer.metrics import info_rmse_squared, inlier_ratio, transform_errors  # noqa: E402
from oaaformer.registration.estimate import ESTIMATORS  # noqa: E402

from sample_data import data_root, real_pairs  # noqa: E402

RMSE_THRESHOLD = 0.2  # 3DMatch registration recall (m)
FPFH_VOXEL = 0.025  # FPFH baseline voxel (m), as the model's
RANSAC_DIST = 0.05  # RANSAC inlier threshold (m), the paper's protocol
INLIER_RADIUS = 0.1  # IR radius (m), 3DMatch's inlier threshold


def pairs(root: Path):
    """Yield ``(name, src (N,3), ref (M,3), T_gt (4,4), info (6,6), overlap, benchmark)``, float64."""
    for pair in real_pairs(root):
        gt = pair["gt"]
        yield (
            pair["name"],
            pair["src_points"],
            pair["ref_points"],
            pair["transform"],
            np.asarray(gt["info_matrix_6x6_gt_info"], np.float64),
            gt["overlap"]["gt_overlap_log"],
            gt.get("benchmark_membership", "?"),
        )


def score(T_est, T_gt, info):
    rre, rte = transform_errors(T_est, T_gt)
    rmse = float(np.sqrt(info_rmse_squared(T_est, T_gt, info)))
    return {
        "rre": rre,
        "rte": rte,
        "rmse": rmse,
        "rr": rmse < RMSE_THRESHOLD,
        "rr_rre_rte": bool(rre < 15.0 and rte < 0.3),
    }


def correspondence_stats(src_corr, ref_corr, T_gt, T_est):
    """IR of the correspondences under the ground truth, and how many of them are inliers
    (< INLIER_RADIUS) under the true and under the estimated pose: a wrong pose with more
    inliers than the truth is a matching failure, not an estimator failure."""
    n = len(src_corr)
    ir_gt = inlier_ratio(src_corr, ref_corr, T_gt, INLIER_RADIUS)
    ir_est = inlier_ratio(src_corr, ref_corr, T_est, INLIER_RADIUS)
    return {"num_corr": n, "ir": ir_gt, "inliers_gt": round(ir_gt * n), "inliers_est": round(ir_est * n)}


def load_model(weights, device, overrides):
    """The model once, with inference-time config overrides (e.g. ``coarse_matching.tau=0.03``)."""
    import oaaformer
    from oaaformer.config.loader import apply_overrides

    model = oaaformer.load_model(weights, device=device)
    if overrides:
        model.cfg = apply_overrides(model.cfg, overrides)
    return model


def run_model(src, ref, model, estimator):
    import oaaformer

    t0 = time.perf_counter()
    res = oaaformer.register(src, ref, estimator=estimator, model=model)
    return res.transform, time.perf_counter() - t0, res


def run_fpfh_ransac(src, ref, seed):
    from oaaformer.registration import fpfh_correspondences, ransac

    t0 = time.perf_counter()
    s, r, _, _ = fpfh_correspondences(src, ref, FPFH_VOXEL)
    T = ransac(s, r, RANSAC_DIST, 50000, 0.999, seed=seed).transform
    return np.asarray(T, np.float64), time.perf_counter() - t0, (s, r)


def _signal(row) -> str:
    """The API's success flag and support margin (model rows only)."""
    if "success_signal" not in row:
        return "-"
    return f"{'yes' if row['success_signal'] else 'no'} ({row['support_margin']:.2f})"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", required=True, help="bundled name or checkpoint path")
    p.add_argument("--estimators", nargs="+", default=["fsr", "lgr"], choices=ESTIMATORS)
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-fpfh", action="store_true", help="skip the FPFH + RANSAC-50k rows")
    p.add_argument("--seeds", type=int, default=3, help="RANSAC seeds per pair (successes are counted over seeds)")
    p.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    p.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help="inference-time config overrides, e.g. coarse_matching.tau=0.03 (weights unchanged)",
    )
    a = p.parse_args()
    root = data_root()
    if not (root / "3dmatch" / "pairs").is_dir():
        sys.exit(f"eval_real_pairs: no 3dmatch/pairs under {root} (set OAAFORMER_DATA)")
    import warnings

    warnings.simplefilter("ignore")  # the API's units/interim-weights warnings are not results
    rows = []
    model = load_model(a.weights, a.device, a.overrides)
    label = a.weights + "".join(f" [{o}]" for o in a.overrides)
    for name, src, ref, T_gt, info, overlap, member in pairs(root):
        for est in a.estimators:
            T, dt, res = run_model(src, ref, model, est)
            rows.append(
                {
                    "pair": name,
                    "benchmark": member,
                    "overlap": overlap,
                    "method": f"{label} + {est.upper()}",
                    "time_s": dt,
                    "success_signal": bool(res.success),
                    "support_margin": float(res.support_margin),
                    **score(T, T_gt, info),
                    **correspondence_stats(res.src_corr_points, res.ref_corr_points, T_gt, T),
                }
            )
        if not a.no_fpfh:
            for seed in range(a.seeds):
                T, dt, (s, r) = run_fpfh_ransac(src, ref, seed)
                rows.append(
                    {
                        "pair": name,
                        "benchmark": member,
                        "overlap": overlap,
                        "method": f"FPFH + RANSAC-50k (seed {seed})",
                        "time_s": dt,
                        **score(T, T_gt, info),
                        **correspondence_stats(s, r, T_gt, T),
                    }
                )
    print(
        "| pair | set | overlap | method | RRE (°) | RTE (m) | RMSE (m) | registered | IR (%) "
        "| inliers true / est. pose | API success (margin) | time (s) |"
    )
    print("|---|---|---:|---|---:|---:|---:|---|---:|---:|---|---:|")
    for r in rows:
        print(
            f"| {r['pair']} | {r['benchmark']} | {r['overlap']:.2f} | {r['method']} | {r['rre']:.2f} | "
            f"{r['rte']:.3f} | {r['rmse']:.3f} | {'yes' if r['rr'] else 'no'} | {100 * r['ir']:.1f} | "
            f"{r['inliers_gt']} / {r['inliers_est']} | {_signal(r)} | {r['time_s']:.1f} |"
        )
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()

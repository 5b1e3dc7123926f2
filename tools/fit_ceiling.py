#!/usr/bin/env python
"""How many of a synthetic benchmark's failures are geometrically ambiguous.

For every pair: the FSR pose of the weights, then the *cloud fit* of that pose and of the
ground-truth pose: the fraction of source points within ``r`` of a reference point once moved
(scipy's KD-tree, float64). A failure whose wrong pose fits the two clouds at least as well as
the truth is ambiguous: the geometry itself prefers the wrong pose, so an estimator that picks a
pose by how well it aligns the clouds cannot recover it. Their count bounds the registration
recall of any such estimator from above: ``RR <= 1 - ambiguous / pairs`` (other wrong poses may
fit better still, so the true ceiling is lower). ``--estimators fsr lgr ...`` pools the wrong
poses of several estimators on the same correspondences, which tightens the bound. Also prints RR
per band of GT overlap. Not a test; results go to docs/benchmarks.md.

    python tools/fit_ceiling.py --weights oaaformer/weights/objects.pth --split test --overlap lo --pairs 200
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch
from scipy.spatial import cKDTree

from oaaformer.metrics import recall_by_overlap
from oaaformer.registration.estimate import ESTIMATORS

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from tune_pose import cache_key, dataset_records, load_records, registered, save_records, validation_set  # noqa: E402


def nearest_distances(src: np.ndarray, ref_tree: cKDTree, T: np.ndarray) -> np.ndarray:
    """``(N,) float64``: distance of each ``src (N, 3)`` point, moved by ``T (4, 4)``, to the reference."""
    dist, _ = ref_tree.query(np.asarray(src, np.float64) @ T[:3, :3].T + T[:3, 3])
    return dist


def cloud_fit(src: np.ndarray, ref: np.ndarray, T: np.ndarray, radius: float) -> float:
    """Fraction of ``src (N, 3)`` points within ``radius`` of ``ref (M, 3)`` after ``T (4, 4)``."""
    return float(np.mean(nearest_distances(src, cKDTree(np.asarray(ref, np.float64)), T) < radius))


def pair_rows(records, data, pose_cfg, eval_cfg, radii, estimators=("fsr",)):
    """One dict per pair: GT overlap, the cloud fit of the GT pose per radius, and for every
    estimator its pose's registered flag and fit (``candidates``). ``registered`` and ``fit_est``
    repeat the first estimator's."""
    from oaaformer.evaluation.pose import estimate, select_top

    rows = []
    for i, rec in enumerate(records):
        item = data[i]
        top = dict(select_top(rec, 5000), transform_gt=rec["transform_gt"])
        # one tree and one query per pose; every radius thresholds the same distances
        tree = cKDTree(np.asarray(item["ref_points"], np.float64))
        d_gt = nearest_distances(item["src_points"], tree, rec["transform_gt"])
        candidates = []
        for method in estimators:
            T = estimate(method, top, pose_cfg)
            d_est = nearest_distances(item["src_points"], tree, T)
            candidates.append(
                {
                    "estimator": method,
                    "registered": registered(T, top, eval_cfg),
                    "fit_est": [float(np.mean(d_est < r)) for r in radii],
                }
            )
        rows.append(
            {
                "pair": i,
                "overlap": float(item["overlap"]),
                "registered": candidates[0]["registered"],
                "fit_gt": [float(np.mean(d_gt < r)) for r in radii],
                "fit_est": candidates[0]["fit_est"],
                "candidates": candidates,
            }
        )
    return rows


def ambiguous_by_pool(row, k: int) -> bool:
    """True when some estimator's wrong pose fits the clouds at radius index ``k`` at least as
    well as the truth: a fit-picking estimator offered that pose would not choose the truth."""
    return any(not c["registered"] and c["fit_est"][k] >= row["fit_gt"][k] for c in row["candidates"])


def summarize(rows, radii) -> str:
    n = len(rows)
    fails = [r for r in rows if not r["registered"]]
    names = [c["estimator"] for c in rows[0].get("candidates", [])]
    first = names[0].upper() if names else "FSR"
    lines = [f"{n} pairs, {first} RR {100.0 * (n - len(fails)) / n:.1f} % ({len(fails)} failures)"]
    for k, radius in enumerate(radii):
        ambiguous = sum(r["fit_est"][k] >= r["fit_gt"][k] for r in fails)
        lines.append(
            f"fit radius {radius:g}: {ambiguous} of the {len(fails)} failures fit the clouds at least as "
            f"well as the truth; fit-based ceiling RR <= {100.0 * (n - ambiguous) / n:.1f} %"
        )
        if len(names) > 1:
            pooled = sum(ambiguous_by_pool(r, k) for r in rows)
            lines.append(
                f"fit radius {radius:g}, wrong poses of {'+'.join(names)} pooled: {pooled} pairs ambiguous; "
                f"ceiling RR <= {100.0 * (n - pooled) / n:.1f} %"
            )
    for band in recall_by_overlap([r["overlap"] for r in rows], [float(r["registered"]) for r in rows]):
        lines.append(
            f"GT overlap [{band['low']:.1f}, {band['high']:.1f}): {band['pairs']:4d} pairs, "
            f"RR {100.0 * band['rr']:5.1f} %"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", required=True, help="checkpoint or exported weights of a synthetic preset")
    ap.add_argument(
        "--split",
        choices=("val", "test"),
        default="val",
        help="validation pairs, or the first --pairs of the fixed benchmark (synthetic[-lo] / synthetic-scenes[-lo])",
    )
    ap.add_argument("--overlap", choices=("normal", "lo"), default="lo")
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument(
        "--radii",
        type=float,
        nargs="+",
        default=None,
        help="cloud-fit radii (default: the config's data.matching_radius and 0.6x it)",
    )
    ap.add_argument("--records", default=None, help="cache of the network outputs (a .pth file), as tune_pose.py")
    ap.add_argument("--per-pair", action="store_true", help="also print one line per failure")
    ap.add_argument(
        "--estimators",
        nargs="+",
        default=["fsr"],
        choices=ESTIMATORS,
        help="pose estimators whose wrong poses are pooled for the ceiling (the first gives RR)",
    )
    args = ap.parse_args()
    if args.pairs < 1:
        raise SystemExit(f"--pairs expected a positive int, got {args.pairs}")

    import oaaformer
    from oaaformer.config.loader import apply_overrides
    from oaaformer.data.synthetic import SyntheticPairs

    model = oaaformer.load_model(args.weights, device="cpu")
    cfg = model.cfg
    if cfg.data.dataset not in ("synthetic", "synthetic-scenes"):
        raise SystemExit(f"--weights: expected weights of a synthetic preset, got config {cfg.name!r}")
    if args.split == "val":
        data = validation_set(cfg, args.overlap, args.pairs)
    else:
        full = SyntheticPairs.from_config(apply_overrides(cfg, [f"data.overlap={args.overlap}"]), "test")
        data = torch.utils.data.Subset(full, range(min(args.pairs, len(full))))
    key = cache_key(args.weights, f"{args.split}-{args.overlap}", len(data), []) if args.records else None
    records = load_records(args.records, key)
    if records is None:
        records = dataset_records(model, cfg, data)
        save_records(args.records, key, records)
    radius = float(cfg.data.matching_radius)
    radii = args.radii or [radius, round(0.6 * radius, 6)]
    rows = pair_rows(records, data, cfg.pose, cfg.eval, radii, args.estimators)
    print(f"{cfg.name} weights {args.weights}, {args.split} split, overlap {args.overlap}")
    print(summarize(rows, radii))
    if args.per_pair:
        for r in rows:
            if not r["registered"]:
                fits = " ".join(
                    f"r={rad:g}: gt {g:.2f} est {e:.2f}" for rad, g, e in zip(radii, r["fit_gt"], r["fit_est"])
                )
                print(f"pair {r['pair']:4d} overlap {r['overlap']:.2f} {fits}")


if __name__ == "__main__":
    main()

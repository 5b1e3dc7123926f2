#!/usr/bin/env python
"""Choose a preset's pose acceptance radius on its validation split (never on the test set).

One network forward per validation pair of the weights' config (the built-in synthetic data;
``--overlap`` picks the setting), then every estimator x radius on the same correspondences,
scored with the config's RR thresholds. The radius is ``pose.acceptance_radius``: FSR's
compatibility width, NMS radius and inlier radius (SPEC §6.3, τ_a) and LGR's τ_lgr (§6.2). Also
prints the RR of an oracle that keeps exactly the GT inliers (residual < radius under the true
pose) and solves one SVD: the ceiling that outlier rejection alone could reach. Not a test;
results go to docs/benchmarks.md.

    python tools/tune_pose.py --weights runs/objects4/last.pth --overlap lo --pairs 200
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
import torch


def validation_records(model, cfg, overlap: str, num_pairs: int):
    """Network outputs of the first ``num_pairs`` validation pairs -> list of record dicts
    (``oaaformer.evaluation.records.model_record`` arrays plus ``transform_gt``)."""
    from oaaformer.data import collate
    from oaaformer.data.synthetic import SyntheticPairs
    from oaaformer.evaluation.records import model_record

    kind = "scenes" if cfg.data.dataset == "synthetic-scenes" else "objects"
    data = SyntheticPairs(kind, overlap, num_pairs=num_pairs, seed=cfg.data.seed, split="val")
    records = []
    with torch.no_grad():
        for i in range(len(data)):
            item = data[i]
            rec = model_record(model(collate([item], cfg), compute_gt=False, estimate=False))
            rec["transform_gt"] = np.asarray(item["transform"], np.float64)
            records.append(rec)
    return records


def oracle_transform(rec, radius: float) -> np.ndarray:
    """SVD on the correspondences that are inliers under the GT pose (the outlier-rejection
    ceiling); the identity with fewer than 3."""
    from oaaformer.registration import weighted_svd
    src, ref, T = rec["src_corr_points"].astype(np.float64), rec["ref_corr_points"].astype(np.float64), rec["transform_gt"]
    keep = np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - ref, axis=1) < radius
    if keep.sum() < 3:
        return np.eye(4)
    return np.asarray(weighted_svd(src[keep], ref[keep]), np.float64)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", required=True, help="checkpoint or exported weights")
    ap.add_argument("--overlap", default=None, help="validation setting (default: the config's data.overlap)")
    ap.add_argument("--pairs", type=int, default=200, help="validation pairs (default 200)")
    ap.add_argument("--radii", type=float, nargs="+", default=[0.1, 0.07, 0.05, 0.03])
    ap.add_argument("--estimators", nargs="+", default=["fsr", "lgr"],
                    help="estimators to score (the oracle row is always added)")
    ap.add_argument("--out", default=None, help="write the table as JSON here")
    args = ap.parse_args()

    import oaaformer
    from oaaformer.evaluation.pose import estimate, select_top
    from oaaformer.metrics import transform_errors

    model = oaaformer.load_model(args.weights, device="cpu")
    cfg = model.cfg
    overlap = args.overlap or cfg.data.overlap
    t0 = time.perf_counter()
    records = validation_records(model, cfg, overlap, args.pairs)
    print(f"{len(records)} validation pairs ({cfg.name}, overlap {overlap}) in {time.perf_counter() - t0:.0f} s; "
          f"RR: RRE < {cfg.eval.rre_threshold} and RTE < {cfg.eval.rte_threshold}")

    def recall(transforms) -> float:
        hits = 0
        for T, rec in zip(transforms, records):
            rre, rte = transform_errors(T, rec["transform_gt"])
            hits += rre < cfg.eval.rre_threshold and rte < cfg.eval.rte_threshold
        return 100.0 * hits / len(records)

    table = {"weights": args.weights, "config": cfg.name, "overlap": overlap, "pairs": len(records), "rows": []}
    print(f"{'estimator':>9} " + " ".join(f"{r:>7g}" for r in args.radii))
    for method in dict.fromkeys(args.estimators + ["oracle"]):  # once each, oracle last
        cells = []
        for radius in args.radii:
            if method == "oracle":
                Ts = [oracle_transform(r, radius) for r in records]
            else:
                pose = dataclasses.replace(cfg.pose, acceptance_radius=radius, lgr_acceptance_radius=radius)
                Ts = [estimate(method, select_top(r, 5000), pose) for r in records]
            cells.append(recall(Ts))
            table["rows"].append({"estimator": method, "radius": radius, "rr": cells[-1]})
        print(f"{method:>9} " + " ".join(f"{c:7.1f}" for c in cells))
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(table, fh, indent=1)


if __name__ == "__main__":
    main()

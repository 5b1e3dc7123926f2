#!/usr/bin/env python
"""Choose a preset's pose acceptance radius on its validation split (never on the test set).

One network forward per validation pair of the weights' config (the built-in synthetic data;
``--overlap`` picks the setting), then every estimator x radius on the same correspondences,
scored with the config's RR thresholds. The radius is ``pose.acceptance_radius``: FSR's
compatibility width, NMS radius and inlier radius (τ_a) and LGR's τ_lgr. Also
prints the RR of an oracle that keeps exactly the GT inliers (residual < radius under the true
pose) and solves one SVD: the ceiling that outlier rejection alone could reach. Not a test;
results go to docs/benchmarks.md.

    python tools/tune_pose.py --weights runs/objects/last.pth --overlap lo --pairs 200
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
import torch


def validation_set(cfg, overlap: str, num_pairs: int):
    """The first ``num_pairs`` validation pairs of the weights' built-in synthetic data."""
    from oaaformer.data.synthetic import SyntheticPairs

    kind = "scenes" if cfg.data.dataset == "synthetic-scenes" else "objects"
    return SyntheticPairs(kind, overlap, num_pairs=num_pairs, seed=cfg.data.seed, split="val")


def validation_records(model, cfg, overlap: str, num_pairs: int):
    """Network outputs of the first ``num_pairs`` validation pairs -> list of record dicts
    (``oaaformer.evaluation.records.model_record`` arrays plus ``transform_gt``)."""
    return dataset_records(model, cfg, validation_set(cfg, overlap, num_pairs))


def dataset_records(model, cfg, data):
    """Network outputs of every pair of ``data`` (``SyntheticPairs`` items, e.g. a ``Subset``) ->
    list of record dicts."""
    from oaaformer.data import collate
    from oaaformer.evaluation.records import model_record

    records = []
    with torch.no_grad():
        for i in range(len(data)):
            item = data[i]
            out = model(collate([item], cfg), compute_gt=False, estimate=False)
            rec = model_record(out)
            rec["transform_gt"] = np.asarray(item["transform"], np.float64)
            # the soft matcher found no coarse match and the top-k fallback ran
            rec["coarse_fallback"] = bool(out.get("coarse_fallback", False))
            records.append(rec)
    return records


def coarse_match_summary(records, cfg) -> str:
    """Median coarse-match count and fallback rate: one calibrates ``coarse_matching.tau`` on
    the validation split so that the median lies in 256-512 and the fallback rarely fires."""
    counts = np.array([len(r["coarse_matches"]) for r in records])
    flags = [r["coarse_fallback"] for r in records if "coarse_fallback" in r]
    text = (
        f"coarse matches: median {np.median(counts):.0f} (target 256-512) at "
        f"coarse_matching.tau={cfg.coarse_matching.tau:g}"
    )
    if cfg.model.soft_matching and flags:
        text += f"; soft-matching fallback on {sum(flags)} of {len(flags)} pairs"
    return text


def inlier_mask(rec, T: np.ndarray, radius: float) -> np.ndarray:
    """``(N,) bool``: correspondences with residual ``|T src - ref| < radius`` (float64)."""
    src, ref = rec["src_corr_points"].astype(np.float64), rec["ref_corr_points"].astype(np.float64)
    return np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - ref, axis=1) < radius


def registered(T: np.ndarray, rec, eval_cfg) -> bool:
    """The RR criterion of the config: RRE and RTE of ``T`` against the pair's GT under their thresholds."""
    from oaaformer.metrics import transform_errors

    rre, rte = transform_errors(T, rec["transform_gt"])
    return bool(rre < eval_cfg.rre_threshold and rte < eval_cfg.rte_threshold)


def pose_at(pose, radius: float, **fsr_changes):
    """``cfg.pose`` with τ_a = τ_lgr = ``radius`` (and FSR options changed)."""
    fsr_cfg = dataclasses.replace(pose.fsr, **fsr_changes)
    return dataclasses.replace(pose, acceptance_radius=radius, lgr_acceptance_radius=radius, fsr=fsr_cfg)


def oracle_transform(rec, radius: float) -> np.ndarray:
    """SVD on the correspondences that are inliers under the GT pose (the outlier-rejection
    ceiling); the identity with fewer than 3."""
    from oaaformer.registration import weighted_svd

    keep = inlier_mask(rec, rec["transform_gt"], radius)
    if keep.sum() < 3:
        return np.eye(4)
    src, ref = rec["src_corr_points"].astype(np.float64), rec["ref_corr_points"].astype(np.float64)
    return np.asarray(weighted_svd(src[keep], ref[keep]), np.float64)


def print_failures(records, pose, radius: float, eval_cfg) -> None:
    """One line per FSR failure: inlier count and score sum under the true and the estimated pose
    (``records``: :func:`oaaformer.evaluation.pose.select_top` selections with ``transform_gt``)."""
    from oaaformer.evaluation.pose import estimate
    from oaaformer.metrics import transform_errors

    def support(rec, T):
        keep = inlier_mask(rec, T, radius)
        return int(keep.sum()), float(rec["corr_scores"][keep].astype(np.float64).sum())

    outvoted = fails = 0
    for i, top in enumerate(records):
        T = estimate("fsr", top, pose)
        if registered(T, top, eval_cfg):
            continue
        rre, rte = transform_errors(T, top["transform_gt"])
        fails += 1
        (n_gt, s_gt), (n_est, s_est) = support(top, top["transform_gt"]), support(top, T)
        outvoted += n_est > n_gt
        print(
            f"pair {i:4d}: {len(top['src_corr_points']):5d} corr; inliers true pose {n_gt:4d} (scores {s_gt:6.2f}), "
            f"FSR pose {n_est:4d} ({s_est:6.2f}); RRE {rre:6.1f} RTE {rte:.3f}"
        )
    print(
        f"{fails} FSR failures; in {outvoted} the wrong pose has more inliers than the true one "
        f"(no consensus count can pick the truth), {fails - outvoted} are search failures"
    )


def _parse_sweep(item: str):
    """``"k=20,40"`` -> ``("k", [20, 40])`` with each value typed like the FSRConfig field."""
    from oaaformer.config.schema import FSRConfig

    key, sep, values = item.partition("=")
    fields = {f.name: f for f in dataclasses.fields(FSRConfig)}
    if not sep or key not in fields or not values:
        raise SystemExit(f"--fsr: expected KEY=V1,V2 with KEY one of {sorted(fields)}, got {item!r}")
    default = getattr(FSRConfig(), key)
    kind = type(default) if default is not None else float
    if kind is bool:
        return key, [v.lower() in ("1", "true", "yes") for v in values.split(",")]
    return key, [kind(v) for v in values.split(",")]


def cache_key(weights: str, overlap: str, num_pairs: int, overrides) -> dict:
    """What the records depend on: the weights' contents, the setting, the pair count, the overrides."""
    from oaaformer.evaluation.cache import file_sha256

    return {
        "weights_sha256": file_sha256(weights),
        "overlap": overlap,
        "pairs": num_pairs,
        "overrides": sorted(overrides),
    }


def load_records(path, key: dict):
    """The cached records of ``path`` when they were made under ``key`` (:func:`cache_key`);
    None otherwise (no cache, or a stale one: it is recomputed and replaced)."""
    import os

    if not path or not os.path.exists(path):
        return None
    from oaaformer.io.safe_pickle import torch_load

    # the restricted loader: numbers, strings, containers and numeric arrays only, no code runs
    blob = torch_load(path, caller="tune_pose --records", what="cached validation records")
    if blob.get("key") != key:
        print(f"--records {path}: made from other weights/setting/pairs; recomputing")
        return None
    return blob["records"]


def save_records(path, key: dict, records) -> None:
    if path:
        from oaaformer.io.atomic import atomic_write

        with atomic_write(path) as fh:
            torch.save({"key": key, "records": records}, fh)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", required=True, help="checkpoint or exported weights")
    ap.add_argument("--overlap", default=None, help="validation setting (default: the config's data.overlap)")
    ap.add_argument("--pairs", type=int, default=200, help="validation pairs (default 200)")
    ap.add_argument("--radii", type=float, nargs="+", default=[0.1, 0.07, 0.05, 0.03])
    ap.add_argument(
        "--estimators", nargs="+", default=["fsr", "lgr"], help="estimators to score (the oracle row is always added)"
    )
    ap.add_argument(
        "--fsr",
        nargs="*",
        default=[],
        metavar="KEY=V1,V2",
        help="also sweep these FSR options (pose.fsr keys) at every radius, one at a time, "
        "e.g. k=20,40 seed_ratio=0.3,1.0",
    )
    ap.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help="inference-time config overrides before the forwards, e.g. point_matching.topk=5 "
        "coarse_matching.k_s=5 (the weights stay the same)",
    )
    ap.add_argument(
        "--records",
        default=None,
        help="cache of the network outputs (a .pth file): read when it exists and matches "
        "--weights/--overlap/--pairs, else written after the forwards",
    )
    ap.add_argument(
        "--failures",
        action="store_true",
        help="per FSR failure at the first radius: inliers (and their score sum) under the true "
        "pose vs under FSR's pose, to tell search failures from a wrong cluster that outvotes the truth",
    )
    ap.add_argument("--out", default=None, help="write the table as JSON here")
    args = ap.parse_args()
    fsr_sweeps = [_parse_sweep(item) for item in args.fsr]

    import oaaformer
    from oaaformer.config.loader import apply_overrides
    from oaaformer.evaluation.pose import estimate, select_top

    model = oaaformer.load_model(args.weights, device="cpu")
    model.cfg = cfg = apply_overrides(model.cfg, args.overrides)
    overlap = args.overlap or cfg.data.overlap
    t0 = time.perf_counter()
    key = cache_key(args.weights, overlap, args.pairs, args.overrides) if args.records else None
    records = load_records(args.records, key)
    if records is None:
        records = validation_records(model, cfg, overlap, args.pairs)
        save_records(args.records, key, records)
    print(
        f"{len(records)} validation pairs ({cfg.name}, overlap {overlap}) in {time.perf_counter() - t0:.0f} s; "
        f"RR: RRE < {cfg.eval.rre_threshold} and RTE < {cfg.eval.rte_threshold}"
    )
    print(coarse_match_summary(records, cfg))

    def recall(transforms) -> float:
        return 100.0 * sum(registered(T, rec, cfg.eval) for T, rec in zip(transforms, records)) / len(records)

    # the estimators' input, selected once (the oracle keeps every correspondence)
    tops = [dict(select_top(r, 5000), transform_gt=r["transform_gt"]) for r in records]

    table = {"weights": args.weights, "config": cfg.name, "overlap": overlap, "pairs": len(records), "rows": []}
    print(f"{'estimator':>9} " + " ".join(f"{r:>7g}" for r in args.radii))
    for method in dict.fromkeys(args.estimators + ["oracle"]):  # once each, oracle last
        cells = []
        for radius in args.radii:
            if method == "oracle":
                Ts = [oracle_transform(r, radius) for r in records]
            else:
                Ts = [estimate(method, top, pose_at(cfg.pose, radius)) for top in tops]
            cells.append(recall(Ts))
            table["rows"].append({"estimator": method, "radius": radius, "rr": cells[-1]})
        print(f"{method:>9} " + " ".join(f"{c:7.1f}" for c in cells))
    for option, values in fsr_sweeps:  # FSR with one option changed at a time
        for value in values:
            cells = []
            for radius in args.radii:
                pose = pose_at(cfg.pose, radius, **{option: value})
                cells.append(recall([estimate("fsr", top, pose) for top in tops]))
                table["rows"].append({"estimator": "fsr", option: value, "radius": radius, "rr": cells[-1]})
            label = f"fsr {option}={value}"
            print(f"{label:>9} " + " ".join(f"{c:7.1f}" for c in cells))
    if args.failures:
        print_failures(tops, pose_at(cfg.pose, args.radii[0]), args.radii[0], cfg.eval)
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(table, fh, indent=1)


if __name__ == "__main__":
    main()

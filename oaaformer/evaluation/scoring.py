"""Per-pair metrics and the per-benchmark summary from cached records."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from oaaformer import metrics as M

__all__ = ["unrotate", "score_pair", "summarize", "pair_scene", "pair_key3"]


def unrotate(T_est: np.ndarray, rotation_ref: np.ndarray, rotation_src: np.ndarray) -> np.ndarray:
    """``A_Q^{-1} T_est A_P`` (homogeneous): an estimate between rotated fragments expressed between
    the original fragments, so the gt.log / gt.info protocol applies (docs/design.md, Design decisions)."""
    AQ = np.eye(4)
    AQ[:3, :3] = rotation_ref
    AP = np.eye(4)
    AP[:3, :3] = rotation_src
    return np.linalg.inv(AQ) @ T_est @ AP


def pair_scene(meta: Mapping[str, Any], protocol: str = "3dmatch") -> str:
    """The reporting group of a pair: the 3DMatch scene, ``seqXX`` on KITTI, ``all`` otherwise
    (the synthetic items' ``scene`` is a per-pair id, not a scene shared by several pairs)."""
    if protocol not in ("3dmatch", "kitti"):
        return "all"
    for k in ("scene", "scene_name"):
        if k in meta:
            return str(meta[k])
    if "seq_id" in meta:
        return f"seq{int(meta['seq_id']):02d}"
    return "all"


def pair_key3(meta: Mapping[str, Any], index: int, protocol: str = "3dmatch"):
    """``(scene, id0, id1)`` with id0 = reference fragment, id1 = source (gt.log order). Outside
    3DMatch the ids are ``(index, index + 2)`` so that no pair is dropped as "consecutive"."""
    id0 = meta.get("ref_frame", meta.get("frag_id0"))
    id1 = meta.get("src_frame", meta.get("frag_id1"))
    if protocol != "3dmatch" or id0 is None or id1 is None:
        return (pair_scene(meta, protocol), int(index), int(index) + 2)
    return (pair_scene(meta, protocol), int(id0), int(id1))


def score_pair(
    arrays: Mapping[str, np.ndarray],
    meta: Mapping[str, Any],
    sel: Mapping[str, np.ndarray],
    T_est: np.ndarray,
    protocol: str,
    cfg,
) -> dict[str, Any]:
    """Every metric of one pair that its record supports.

    Args:
        arrays, meta: the cached record (:mod:`oaaformer.evaluation.records`).
        sel: the top-N correspondences (:func:`oaaformer.evaluation.pose.select_top`).
        T_est: ``(4, 4)`` estimate in the frames fed to the model.
        protocol: the benchmark protocol (:class:`BenchmarkSpec`).
        cfg: the resolved Config (``cfg.eval`` thresholds, ``cfg.overlap.theta_o``).
    Returns:
        A flat JSON-able dict (NaN where a metric does not apply).
    """
    ev = cfg.eval
    T_gt = arrays["transform_gt"]
    row: dict[str, Any] = {"num_corr": int(len(sel["corr_scores"]))}
    ir = M.inlier_ratio(sel["src_corr_points"], sel["ref_corr_points"], T_gt, ev.inlier_radius)
    row["ir"] = ir
    row["fmr"] = float(M.feature_match_success(ir, ev.fmr_threshold))
    rre, rte = M.transform_errors(T_est, T_gt)  # both invariant under the benchmark rotations
    row["rre"], row["rte"] = rre, rte
    if "info" in arrays:
        T_b = T_est
        T_gt_b = arrays.get("transform_gt_benchmark", T_gt)
        if "rotation_ref" in arrays:
            T_b = unrotate(T_est, arrays["rotation_ref"], arrays["rotation_src"])
        e2 = M.info_rmse_squared(T_b, T_gt_b, arrays["info"])
        row["rmse"] = math.sqrt(e2) if math.isfinite(e2) else float("inf")
        row["rr"] = float(e2 < ev.rmse_threshold**2)
    elif protocol == "kitti":
        row["rr"] = float(M.kitti_success(rre, rte, ev.rre_threshold, ev.rte_threshold))
    else:
        row["rr"] = float(rre < ev.rre_threshold and rte < ev.rte_threshold)
    iso_rre, iso_rte = M.isotropic_errors(T_est, T_gt)
    row["rre_iso"], row["rte_iso"] = iso_rre, iso_rte
    if "raw_points" in arrays and "src_points" in arrays:
        row["cd"] = M.modified_chamfer_distance(
            arrays["src_points"], arrays["ref_points"], arrays["raw_points"], T_est, T_gt
        )
    if "coarse_matches" in arrays and "gt_node_corr" in arrays:
        row["pir"] = M.patch_inlier_ratio(
            arrays["coarse_matches"], arrays["gt_node_corr"], arrays.get("gt_node_overlaps")
        )
        if {"ref_overlap", "src_overlap"} <= set(arrays):
            if {"ref_overlap_labels", "src_overlap_labels"} <= set(arrays):  # the model's overlap labels
                ref_l, src_l = arrays["ref_overlap_labels"], arrays["src_overlap_labels"]
            else:
                ref_l, src_l = M.overlap_labels_from_corr(
                    arrays["gt_node_corr"],
                    len(arrays["ref_overlap"]),
                    len(arrays["src_overlap"]),
                    arrays.get("gt_node_overlaps"),
                )
            row["pop"] = M.patch_overlap_precision(
                arrays["ref_overlap"], ref_l, arrays["src_overlap"], src_l, cfg.overlap.theta_o
            )
    if "coarse_matches" in arrays:
        row["num_coarse"] = int(len(arrays["coarse_matches"]))
    return row


def _mean(values: list[float]) -> float:
    v = [x for x in values if x is not None and not (isinstance(x, float) and math.isnan(x))]
    return float(np.mean(v)) if v else float("nan")


def summarize(rows: list[dict[str, Any]], protocol: str, cfg) -> dict[str, Any]:
    """Benchmark summary from the per-pair rows (each row carries ``scene`` and ``key3``).

    3DMatch-type protocols average per scene, then over scenes (FMR / IR on every pair, RR only on
    pairs with ``id1 > id0 + 1`` by the info-matrix test); KITTI uses :func:`kitti_metrics`;
    ModelNet averages RRE / RTE / CD over all pairs. Where the pairs carry their GT ``overlap``,
    ``rr_by_overlap`` gives RR per overlap band (pooled, not per scene). Fractions are in [0, 1]
    here (the printed table shows percentages).
    """
    out: dict[str, Any] = {"num_pairs": len(rows)}
    if not rows:
        return out
    scenes = [r["scene"] for r in rows]
    ir = M.per_scene_mean([r["ir"] for r in rows], scenes)
    fmr = M.per_scene_mean([r["fmr"] for r in rows], scenes)
    out["ir"], out["fmr"] = ir["mean"], fmr["mean"]
    per_scene: dict[str, dict[str, float]] = {
        s: {"ir": ir["per_scene"][s], "fmr": fmr["per_scene"][s]} for s in ir["per_scene"]
    }
    for key in ("pir", "pop"):
        if any(key in r for r in rows):
            agg = M.per_scene_mean([r.get(key, float("nan")) for r in rows], scenes)
            out[key] = agg["mean"]
            for s, v in agg["per_scene"].items():
                per_scene[s][key] = v
    has_info = all("rmse" in r for r in rows)
    rr_rows = rows  # the pairs RR is computed on
    if protocol in ("3dmatch", "synthetic-scenes") and has_info:
        evaluated = rr_rows = [r for r in rows if M.is_evaluated_pair(r["key3"][1], r["key3"][2])]
        hits: dict[str, list[float]] = {}
        for r in evaluated:
            hits.setdefault(r["scene"], []).append(r["rr"])
        rr_scene = {s: float(np.mean(v)) for s, v in hits.items()}
        out["rr"] = float(np.mean(list(rr_scene.values()))) if rr_scene else float("nan")
        out["num_rr_pairs"] = len(evaluated)
        for s, v in rr_scene.items():
            per_scene[s]["rr"] = v
        ok = [r for r in evaluated if r["rr"] > 0]
        out["rre_success"] = _mean([r["rre"] for r in ok])
        out["rte_success"] = _mean([r["rte"] for r in ok])
        out["rr_protocol"] = f"info-matrix RMSE < {cfg.eval.rmse_threshold:.2f} (id1 > id0 + 1)"
    elif protocol == "kitti":
        k = M.kitti_metrics(
            [r["rre"] for r in rows], [r["rte"] for r in rows], cfg.eval.rre_threshold, cfg.eval.rte_threshold
        )
        out.update({"rr": k["rr"], "rre": k["rre"], "rte_cm": k["rte_cm"], "num_rr_pairs": k["num_pairs"]})
        out["rr_protocol"] = f"RRE < {cfg.eval.rre_threshold} deg and RTE < {cfg.eval.rte_threshold} m"
    else:
        out["rr"] = _mean([r["rr"] for r in rows])
        out["num_rr_pairs"] = len(rows)
        out["rr_protocol"] = f"RRE < {cfg.eval.rre_threshold} deg and RTE < {cfg.eval.rte_threshold}"
        ok = [r for r in rows if r["rr"] > 0]
        out["rre_success"] = _mean([r["rre"] for r in ok])
        out["rte_success"] = _mean([r["rte"] for r in ok])
    if protocol in ("modelnet", "synthetic-objects"):
        out["rre_iso"] = _mean([r["rre_iso"] for r in rows])
        out["rte_iso"] = _mean([r["rte_iso"] for r in rows])
    if any("cd" in r for r in rows):
        out["cd"] = _mean([r.get("cd", float("nan")) for r in rows])
    overlaps = [float(r.get("overlap", float("nan"))) for r in rr_rows]
    if any(math.isfinite(v) for v in overlaps):  # pooled over scenes, unlike the protocol's RR
        out["rr_by_overlap"] = M.recall_by_overlap(overlaps, [r["rr"] for r in rr_rows])
    out["rre_mean_all"] = _mean([r["rre"] for r in rows])
    out["rte_mean_all"] = _mean([r["rte"] for r in rows])
    out["per_scene"] = per_scene
    return out

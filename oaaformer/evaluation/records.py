"""Turn a model (or FPFH) output and a dataset item into a cacheable per-pair record.

A record is ``(arrays, meta)``: ``arrays`` holds numpy arrays only (what the estimators and the
metrics need), ``meta`` JSON-able values (pair identity, GT, timings). Stored per pair:

* correspondences: ``src_corr_points, ref_corr_points (K,3) float32``, ``corr_scores (K,)``,
  ``corr_patch (K,) int64`` (LGR), ``corr_feat_sqdist (K,) float32`` = ``||f^P_k - f^Q_k||²`` of the
  L2-normalised fine features, which is all FSR reads of the features (its feature-similarity term);
  storing it instead of two ``(K,256)`` tables keeps 3DMatch's cache ~100x smaller;
* coarse level: ``ref_points_c, src_points_c``, ``ref_overlap, src_overlap``,
  ``coarse_matches (M,2)``, ``coarse_scores`` and, when available, the GT set A
  ``gt_node_corr (G,2), gt_node_overlaps (G,)`` and the ODM labels ``ref_overlap_labels,
  src_overlap_labels`` (PIR / POP);
* the model's own estimate ``model_transform (4,4)``;
* GT: ``transform_gt (4,4)`` as fed to the model, and for rotated benchmarks the rotations
  ``rotation_ref, rotation_src (3,3)`` plus ``transform_gt_benchmark`` (the gt.log matrix);
  ``info (6,6)`` when the benchmark has one;
* object benchmarks (CD): ``src_points, ref_points, raw_points``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = [
    "to_numpy",
    "unwrap_pair_output",
    "model_record",
    "fpfh_record",
    "item_record",
    "feature_sqdist",
    "META_KEYS",
]

# item keys copied into meta when present (identity of the pair)
META_KEYS = (
    "scene",
    "scene_name",
    "seq_id",
    "src_frame",
    "ref_frame",
    "frag_id0",
    "frag_id1",
    "frame0",
    "frame1",
    "overlap",
    "index",
    "name",
    "pair_id",
)

# item keys that may hold the clean raw cloud X (ModelNet CD)
_RAW_KEYS = ("raw_points", "points_raw", "clean_points", "ref_clean_points")
_ROT_REF_KEYS = ("rotation_ref", "ref_rotation", "rot_ref")
_ROT_SRC_KEYS = ("rotation_src", "src_rotation", "rot_src")
_GT_UNROT_KEYS = ("transform_benchmark", "transform_unrotated", "transform_gt_benchmark", "gt_log_transform")
_A_KEYS = (("gt_node_corr", "gt_node_overlaps"), ("gt_node_corr_indices", "gt_node_corr_overlaps"))


def to_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach()
        if x.dtype.is_floating_point and x.element_size() < 4:  # bf16 / fp16 (autocast)
            x = x.float()
        return x.cpu().numpy()
    return np.asarray(x)


def unwrap_pair_output(out: Mapping[str, Any]) -> Mapping[str, Any]:
    """The per-pair dict of a model output (B == 1 holds it directly; B > 1 under ``pairs``)."""
    if "pairs" in out and isinstance(out["pairs"], (list, tuple)):
        if len(out["pairs"]) != 1:
            raise ValueError(f"unwrap_pair_output: out['pairs'] expected one pair, got {len(out['pairs'])}")
        return out["pairs"][0]
    return out


def feature_sqdist(src_feats, ref_feats) -> np.ndarray:
    """``(K,) float32`` squared L2 distance between the two endpoint features of each correspondence."""
    a = to_numpy(src_feats).astype(np.float64)
    b = to_numpy(ref_feats).astype(np.float64)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(
            f"feature_sqdist: src_feats and ref_feats expected equal (K, D) shapes, got {a.shape} and {b.shape}"
        )
    return np.sum((a - b) ** 2, axis=1).astype(np.float32)


def _req(out: Mapping[str, Any], key: str, func: str) -> Any:
    if key not in out:
        raise KeyError(
            f"{func}: model output lacks {key!r} (docs/design.md, Model output contract); got keys {sorted(out)}"
        )
    return out[key]


def model_record(out: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Arrays of one pair's model output (see the module docstring)."""
    f = "model_record"
    out = unwrap_pair_output(out)
    rec: dict[str, np.ndarray] = {
        "src_corr_points": to_numpy(_req(out, "src_corr_points", f)).astype(np.float32).reshape(-1, 3),
        "ref_corr_points": to_numpy(_req(out, "ref_corr_points", f)).astype(np.float32).reshape(-1, 3),
        "corr_scores": to_numpy(_req(out, "corr_scores", f)).astype(np.float32).reshape(-1),
    }
    k = len(rec["corr_scores"])
    if "corr_patch" in out:
        rec["corr_patch"] = to_numpy(out["corr_patch"]).astype(np.int64).reshape(-1)
    if "src_corr_feats" in out and "ref_corr_feats" in out:
        rec["corr_feat_sqdist"] = feature_sqdist(out["src_corr_feats"], out["ref_corr_feats"]).reshape(-1)
    for key in ("ref_points_c", "src_points_c"):
        if key in out:
            rec[key] = to_numpy(out[key]).astype(np.float32).reshape(-1, 3)
    for key in ("ref_overlap", "src_overlap", "coarse_scores"):
        if key in out:
            rec[key] = to_numpy(out[key]).astype(np.float32).reshape(-1)
    if "coarse_matches" in out:
        rec["coarse_matches"] = to_numpy(out["coarse_matches"]).astype(np.int64).reshape(-1, 2)
    for corr_key, ov_key in _A_KEYS:
        if corr_key in out:
            rec["gt_node_corr"] = to_numpy(out[corr_key]).astype(np.int64).reshape(-1, 2)
            if ov_key in out:
                rec["gt_node_overlaps"] = to_numpy(out[ov_key]).astype(np.float32).reshape(-1)
            break
    for key in ("ref_overlap_labels", "src_overlap_labels"):
        if key in out:
            rec[key] = to_numpy(out[key]).astype(np.float32).reshape(-1)
    if "transform" in out:
        rec["model_transform"] = to_numpy(out["transform"]).astype(np.float64).reshape(4, 4)
    for key in ("corr_patch", "corr_feat_sqdist"):
        if key in rec and len(rec[key]) != k:
            raise ValueError(f"{f}: {key} expected {k} entries (one per correspondence), got {len(rec[key])}")
    return rec


def fpfh_record(src_corr, ref_corr, src_feats, ref_feats) -> dict[str, np.ndarray]:
    """Arrays of an FPFH baseline pair. FPFH has no confidence: the #samples protocol ranks the
    correspondences by feature distance (``corr_scores = 1 / (1 + ||f^P - f^Q||)``) and the
    estimators get no scores (``has_scores`` false in the meta)."""
    d2 = feature_sqdist(src_feats, ref_feats)
    return {
        "src_corr_points": to_numpy(src_corr).astype(np.float32).reshape(-1, 3),
        "ref_corr_points": to_numpy(ref_corr).astype(np.float32).reshape(-1, 3),
        "corr_scores": (1.0 / (1.0 + np.sqrt(d2))).astype(np.float32),
        "corr_feat_sqdist": d2,
    }


def _first(item: Mapping[str, Any], keys) -> Any | None:
    for k in keys:
        if k in item and item[k] is not None:
            return item[k]
    return None


def item_record(item: Mapping[str, Any], keep_clouds: bool) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """GT arrays and identity meta of a dataset item (see the module docstring)."""
    f = "item_record"
    if "transform" not in item or item["transform"] is None:
        raise ValueError(f"{f}: the benchmark item has no ground-truth 'transform'; got keys {sorted(item)}")
    arrays: dict[str, np.ndarray] = {"transform_gt": to_numpy(item["transform"]).astype(np.float64).reshape(4, 4)}
    if item.get("info") is not None:
        arrays["info"] = to_numpy(item["info"]).astype(np.float64).reshape(6, 6)
    rq, rp = _first(item, _ROT_REF_KEYS), _first(item, _ROT_SRC_KEYS)
    if rq is not None and rp is not None:
        arrays["rotation_ref"] = to_numpy(rq).astype(np.float64).reshape(3, 3)
        arrays["rotation_src"] = to_numpy(rp).astype(np.float64).reshape(3, 3)
    gt_b = _first(item, _GT_UNROT_KEYS)
    if gt_b is not None:
        arrays["transform_gt_benchmark"] = to_numpy(gt_b).astype(np.float64).reshape(4, 4)
    if keep_clouds:
        arrays["src_points"] = to_numpy(item["src_points"]).astype(np.float32).reshape(-1, 3)
        arrays["ref_points"] = to_numpy(item["ref_points"]).astype(np.float32).reshape(-1, 3)
        raw = _first(item, _RAW_KEYS)
        if raw is not None:
            arrays["raw_points"] = to_numpy(raw).astype(np.float32).reshape(-1, 3)
    meta: dict[str, Any] = {}
    for k in META_KEYS:
        if k in item and item[k] is not None:
            v = item[k]
            if hasattr(v, "item") and getattr(v, "ndim", 1) == 0:
                v = v.item()
            if isinstance(v, (str, int, float, bool, np.integer, np.floating)):
                meta[k] = v.item() if isinstance(v, np.generic) else v
    meta["num_src_points"] = int(len(item["src_points"]))
    meta["num_ref_points"] = int(len(item["ref_points"]))
    return arrays, meta

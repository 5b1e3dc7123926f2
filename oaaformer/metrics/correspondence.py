"""Correspondence metrics: Inlier Ratio and Feature Matching Recall."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ._checks import apply_transform, as_f64, as_transform


def inlier_ratio(src_corr_points, ref_corr_points, transform_gt, radius: float = 0.1) -> float:
    """IR: fraction of correspondences with ``||T_gt p - q|| < radius``.

    Args:
        src_corr_points: ``(K, 3)`` source endpoints p.
        ref_corr_points: ``(K, 3)`` reference endpoints q.
        transform_gt: ``(4, 4)`` ground truth, source -> reference.
        radius: inlier threshold (0.1 m on 3DMatch, 0.1 object units on ModelNet).
    Returns:
        IR in [0, 1]; an empty set has IR 0 (it cannot pass FMR).
    """
    p = as_f64(src_corr_points, "inlier_ratio", "src_corr_points", (None, 3))
    q = as_f64(ref_corr_points, "inlier_ratio", "ref_corr_points", (None, 3))
    if len(p) != len(q):
        raise ValueError(
            f"inlier_ratio: src_corr_points and ref_corr_points expected the same length, got {len(p)} and {len(q)}"
        )
    if not radius > 0:
        raise ValueError(f"inlier_ratio: radius expected > 0, got {radius}")
    T = as_transform(transform_gt, "inlier_ratio", "transform_gt")
    if len(p) == 0:
        return 0.0
    res = np.linalg.norm(apply_transform(p, T) - q, axis=1)
    return float(np.mean(res < radius))


def feature_match_success(ir: float, threshold: float = 0.05) -> bool:
    """One pair's FMR indicator: ``IR >= threshold`` (GeoTr uses ``>=``; the paper says "exceeding")."""
    return bool(ir >= threshold)


def feature_matching_recall(inlier_ratios: Iterable[float], threshold: float = 0.05) -> float:
    """FMR: fraction of pairs with ``IR >= threshold`` (pooled over the given pairs).

    Per-scene-then-mean reporting is done by :mod:`oaaformer.metrics.aggregate`.
    """
    irs = np.asarray(list(inlier_ratios), dtype=np.float64)
    if irs.size == 0:
        return float("nan")
    return float(np.mean(irs >= threshold))

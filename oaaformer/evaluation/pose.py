"""The #samples protocol and the pose stage: top-N correspondences by score, then an estimator."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from oaaformer.registration.estimate import ESTIMATORS

__all__ = ["ESTIMATORS", "SAMPLE_COUNTS", "select_top", "surrogate_features", "estimate"]

SAMPLE_COUNTS = (5000, 2500, 1000, 500, 250)
_PER_CORR = ("src_corr_points", "ref_corr_points", "corr_scores", "corr_patch", "corr_feat_sqdist")


def select_top(arrays: Mapping[str, np.ndarray], num_samples: int) -> dict[str, np.ndarray]:
    """Keep the top-``num_samples`` correspondences by ``corr_scores`` (all of them if fewer).

    Ties keep the original order (stable sort), so the selection is deterministic.

    Returns:
        The per-correspondence arrays of the selection (``_PER_CORR`` keys that exist).
    """
    if num_samples <= 0:
        raise ValueError(f"select_top: num_samples expected > 0, got {num_samples}")
    scores = np.asarray(arrays["corr_scores"], dtype=np.float64)
    order = np.argsort(-scores, kind="stable")[:num_samples]
    return {k: np.asarray(arrays[k])[order] for k in _PER_CORR if k in arrays}


def surrogate_features(corr_feat_sqdist: np.ndarray):
    """1-D features ``(sqrt(d), 0)`` whose squared distance is exactly ``d``: FSR only uses
    ``||f^P_k - f^Q_k||²`` (its feature-similarity term), so the cache keeps just that. Returns
    ``(src_feats (K,1), ref_feats (K,1)) float32``."""
    d = np.sqrt(np.maximum(np.asarray(corr_feat_sqdist, dtype=np.float64), 0.0))
    return d[:, None].astype(np.float32), np.zeros((len(d), 1), np.float32)


def _transform_of(result: Any) -> np.ndarray:
    T = getattr(result, "transform", None)
    if T is None:
        T = getattr(result, "transformation", result)
    if hasattr(T, "detach"):
        T = T.detach().cpu().numpy()
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"estimate: the estimator returned a transform of shape {T.shape}, expected (4, 4)")
    return T


def estimate(method: str, sel: Mapping[str, np.ndarray], pose_cfg, use_scores: bool = True) -> np.ndarray:
    """Run one pose estimator on a selection from :func:`select_top`.

    Args:
        method: ``ransac | svd | lgr | fsr``.
        sel: per-correspondence arrays.
        pose_cfg: ``cfg.pose`` (radii, RANSAC settings, FSR options).
        use_scores: pass ``corr_scores`` as confidences (False for FPFH, which has none).
    Returns:
        ``(4, 4) float64`` estimate, source -> reference. With fewer than 3 correspondences the
        identity (a failed registration) is returned without calling the estimator.
    """
    if method not in ESTIMATORS:
        raise ValueError(f"estimate: method expected one of {ESTIMATORS}, got {method!r}")
    src = np.ascontiguousarray(sel["src_corr_points"], dtype=np.float64)
    ref = np.ascontiguousarray(sel["ref_corr_points"], dtype=np.float64)
    if len(src) < 3:
        return np.eye(4)
    scores: np.ndarray | None = np.ascontiguousarray(sel["corr_scores"], dtype=np.float64) if use_scores else None
    src_f = ref_f = None
    if "corr_feat_sqdist" in sel:
        src_f, ref_f = surrogate_features(sel["corr_feat_sqdist"])
    patch = sel.get("corr_patch")
    if method == "lgr" and patch is None:
        raise ValueError(
            "estimate: the lgr estimator needs corr_patch (the coarse match of each "
            "correspondence), which this method's outputs do not have; use ransac or fsr"
        )
    from oaaformer import registration as reg

    result = reg.estimate_transform(method, src, ref, scores, src_f, ref_f, patch, pose_cfg)
    return _transform_of(result)

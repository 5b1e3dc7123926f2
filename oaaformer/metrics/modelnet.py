"""ModelNet / ModelLoNet metrics (RPM-Net definitions): isotropic RRE / RTE (see
:func:`oaaformer.metrics.rotation.isotropic_errors`) and the modified Chamfer distance."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ._checks import apply_transform, as_f64, as_transform


def _mean_sq_nn(query: np.ndarray, support: np.ndarray) -> float:
    d, _ = cKDTree(support).query(query, k=1)
    return float(np.mean(d**2))


def modified_chamfer_distance(src_points, ref_points, raw_points, T_est, T_gt) -> float:
    """Modified Chamfer distance against the clean raw cloud X (mean of **squared** distances).

    ``CD = mean_{x∈src} min_{y∈X} ||T_est x − y||² + mean_{y∈ref} min_{x∈X} ||y − T_est T_gt⁻¹ x||²``

    This is Predator's / RegTR's "mean-sq" value; GeoTr's square-rooted variant is not used.

    Args:
        src_points: ``(N, 3)`` source cloud as fed to the network (cropped, noisy, transformed).
        ref_points: ``(M, 3)`` reference cloud.
        raw_points: ``(R, 3)`` clean raw cloud X in the reference frame.
        T_est, T_gt: ``(4, 4)`` source -> reference.
    """
    f = "modified_chamfer_distance"
    src = as_f64(src_points, f, "src_points", (None, 3))
    ref = as_f64(ref_points, f, "ref_points", (None, 3))
    raw = as_f64(raw_points, f, "raw_points", (None, 3))
    Te = as_transform(T_est, f, "T_est")
    Tg = as_transform(T_gt, f, "T_gt")
    for name, arr in (("src_points", src), ("ref_points", ref), ("raw_points", raw)):
        if len(arr) == 0:
            raise ValueError(f"{f}: {name} expected at least one point, got 0")
    src_clean = apply_transform(raw, Te @ np.linalg.inv(Tg))  # X seen through the estimate
    return _mean_sq_nn(apply_transform(src, Te), raw) + _mean_sq_nn(ref, src_clean)

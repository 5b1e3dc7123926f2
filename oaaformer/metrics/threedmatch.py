"""3DMatch / 3DLoMatch registration recall by the info-matrix protocol.

Convention: ``T_gt`` (gt.log) maps fragment id1 (source) into fragment id0 (reference); the
estimate ``T_est`` has the same direction. ``info`` is the 6x6 gt.info matrix Σ in the order
``(t_x, t_y, t_z, q_x, q_y, q_z)``; ``Σ[0][0]`` (the number of points used) is the normaliser.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping

import numpy as np

from ._checks import as_f64, as_transform
from .rotation import mat2quat


def information_matrix(points) -> np.ndarray:
    """The 6x6 information matrix of ``points (N, 3)`` (source frame), ElasticReconstruction style:
    ``Σ = Σ_p J(p)ᵀ J(p)`` with ``J(p) = [I | −2[p]×]``, so that for a small motion ΔT with
    quaternion ``(w, q)``, ``ξᵀ Σ ξ / Σ_00 ≈ mean_p ||ΔT p − p||²`` (``Σ_00 = N``).
    Returns ``(6, 6) float64``."""
    P = as_f64(points, "information_matrix", "points", (None, 3))
    x, y, z = P.T
    J = np.zeros((len(P), 3, 6))
    J[:, 0, 0] = J[:, 1, 1] = J[:, 2, 2] = 1.0
    J[:, 0, 4], J[:, 0, 5] = 2 * z, -2 * y
    J[:, 1, 3], J[:, 1, 5] = -2 * z, 2 * x
    J[:, 2, 3], J[:, 2, 4] = 2 * y, -2 * x
    return np.einsum("nki,nkj->ij", J, J)


def overlap_information_matrix(src_points, ref_points, T_gt, radius: float) -> np.ndarray:
    """:func:`information_matrix` of the source points that have a reference point within
    ``radius`` under the ground truth (the overlap), for benchmarks without a gt.info (the
    synthetic scenes). All-zero when nothing overlaps (the pair then fails, as a zero gt.info)."""
    from scipy.spatial import cKDTree

    f = "overlap_information_matrix"
    src = as_f64(src_points, f, "src_points", (None, 3))
    ref = as_f64(ref_points, f, "ref_points", (None, 3))
    T = as_transform(T_gt, f, "T_gt")
    if len(src) == 0 or len(ref) == 0:
        return np.zeros((6, 6))
    d, _ = cKDTree(ref).query(src @ T[:3, :3].T + T[:3, 3], k=1)
    return information_matrix(src[d < radius])


def is_evaluated_pair(id0: int, id1: int) -> bool:
    """Whether a benchmark pair enters RR: only non-consecutive fragments, ``id1 > id0 + 1``."""
    return int(id1) > int(id0) + 1


def info_rmse_squared(T_est, T_gt, info) -> float:
    """Squared RMSE approximation ``ξᵀ Σ ξ / Σ_00`` of the 3DMatch protocol.

    ``ΔT = T_gt^{-1} T_est``, ``ξ = [Δt; q_x, q_y, q_z]`` with ``q`` the nibabel quaternion of ΔR
    (``w >= 0``).

    Args:
        T_est, T_gt: ``(4, 4)`` transforms (source -> reference).
        info: ``(6, 6)`` information matrix Σ.
    Returns:
        RMSE² in m²; ``inf`` when ``Σ_00 <= 0`` (e.g. the all-zero Predator entry for
        3DLoMatch home_md 23-25), so such a pair fails instead of producing NaN.
    """
    Te = as_transform(T_est, "info_rmse_squared", "T_est")
    Tg = as_transform(T_gt, "info_rmse_squared", "T_gt")
    S = as_f64(info, "info_rmse_squared", "info", (6, 6))
    if not S[0, 0] > 0 or not np.all(np.isfinite(S)):
        return float("inf")
    D = np.linalg.inv(Tg) @ Te
    q = mat2quat(D[:3, :3])
    xi = np.concatenate([D[:3, 3], q[1:]])
    return float(xi @ S @ xi / S[0, 0])


def info_registration_success(T_est, T_gt, info, rmse_threshold: float = 0.2) -> bool:
    """One pair's RR indicator: ``RMSE² < rmse_threshold²`` (strict)."""
    return bool(info_rmse_squared(T_est, T_gt, info) < rmse_threshold**2)


def registration_recall_3dmatch(
    gt: Mapping[tuple[Hashable, int, int], tuple[np.ndarray, np.ndarray]],
    estimates: Mapping[tuple[Hashable, int, int], np.ndarray | None],
    rmse_threshold: float = 0.2,
) -> dict[str, object]:
    """3DMatch RR: per-scene recall over the evaluated GT pairs, then the mean over scenes.

    Args:
        gt: ``(scene, id0, id1) -> (T_gt (4,4), info (6,6))`` for every benchmark pair; pairs
            with ``id1 <= id0 + 1`` are ignored.
        estimates: ``(scene, id0, id1) -> T_est (4,4)``; a missing key or ``None`` is a failure.
        rmse_threshold: metres (0.2).
    Returns:
        ``{"rr": mean over scenes, "per_scene": {scene: recall}, "num_pairs": {scene: n},
        "success": {(scene, id0, id1): bool}, "rmse2": {key: float}}``. ``rr`` is NaN when no
        pair is evaluated.
    """
    if not rmse_threshold > 0:
        raise ValueError(f"registration_recall_3dmatch: rmse_threshold expected > 0, got {rmse_threshold}")
    success: dict = {}
    rmse2: dict = {}
    per_scene_hits: dict = {}
    per_scene_n: dict = {}
    for key, (T_gt, info) in gt.items():
        if len(key) != 3:
            raise ValueError(f"registration_recall_3dmatch: gt keys expected (scene, id0, id1), got {key!r}")
        scene, id0, id1 = key
        if not is_evaluated_pair(id0, id1):
            continue
        T_est = estimates.get(key)
        e = float("inf") if T_est is None else info_rmse_squared(T_est, T_gt, info)
        ok = e < rmse_threshold**2
        success[key] = ok
        rmse2[key] = e
        per_scene_n[scene] = per_scene_n.get(scene, 0) + 1
        per_scene_hits[scene] = per_scene_hits.get(scene, 0) + int(ok)
    per_scene = {s: per_scene_hits[s] / per_scene_n[s] for s in per_scene_n}
    rr = float(np.mean(list(per_scene.values()))) if per_scene else float("nan")
    return {"rr": rr, "per_scene": per_scene, "num_pairs": per_scene_n, "success": success, "rmse2": rmse2}

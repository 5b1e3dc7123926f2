"""Rotation / translation errors and nibabel's quaternion convention.

All inputs are float64 (converted); transforms map source onto reference (docs/design.md, Conventions).
"""

from __future__ import annotations

import numpy as np

from ._checks import as_f64, as_transform


def mat2quat(R) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` of a rotation matrix, nibabel ``mat2quat`` convention.

    Bar-Itzhack's method (nearest orthonormal rotation, so slightly non-orthonormal matrices such
    as the gt.log ones are fine): the eigenvector of the largest eigenvalue of the symmetric 4x4
    matrix K, sign chosen so that ``w >= 0``. The 3DMatch RMSE mixes t and q, so the sign matters.

    Args:
        R: ``(3, 3)`` rotation (float64).
    Returns:
        ``(4,) float64`` ``[w, x, y, z]`` with ``w >= 0``.
    """
    M = as_f64(R, "mat2quat", "R", (3, 3))
    qxx, qyx, qzx, qxy, qyy, qzy, qxz, qyz, qzz = M.flat
    # Only the lower triangle is read by eigh (as in nibabel).
    K = (
        np.array(
            [
                [qxx - qyy - qzz, 0.0, 0.0, 0.0],
                [qyx + qxy, qyy - qxx - qzz, 0.0, 0.0],
                [qzx + qxz, qzy + qyz, qzz - qxx - qyy, 0.0],
                [qyz - qzy, qzx - qxz, qxy - qyx, qxx + qyy + qzz],
            ]
        )
        / 3.0
    )
    vals, vecs = np.linalg.eigh(K)
    q = vecs[[3, 0, 1, 2], np.argmax(vals)]
    if q[0] < 0:
        q = -q
    return q


def relative_rotation_error(R_est, R_gt) -> float:
    """RRE in degrees: ``arccos(clip((tr(R_est^T R_gt) - 1) / 2, -1, 1))`` (geodesic angle).

    Args:
        R_est, R_gt: ``(3, 3)`` rotations.
    """
    a = as_f64(R_est, "relative_rotation_error", "R_est", (3, 3))
    b = as_f64(R_gt, "relative_rotation_error", "R_gt", (3, 3))
    cos = np.clip((np.trace(a.T @ b) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


def relative_translation_error(t_est, t_gt) -> float:
    """RTE ``||t_est - t_gt||`` (units of the data; metres for scenes)."""
    a = as_f64(t_est, "relative_translation_error", "t_est", (3,))
    b = as_f64(t_gt, "relative_translation_error", "t_gt", (3,))
    return float(np.linalg.norm(a - b))


def transform_errors(T_est, T_gt) -> tuple[float, float]:
    """``(RRE degrees, RTE)`` of two ``(4, 4)`` transforms (3DMatch / KITTI definitions)."""
    a = as_transform(T_est, "transform_errors", "T_est")
    b = as_transform(T_gt, "transform_errors", "T_gt")
    return (relative_rotation_error(a[:3, :3], b[:3, :3]), relative_translation_error(a[:3, 3], b[:3, 3]))


def isotropic_errors(T_est, T_gt) -> tuple[float, float]:
    """RPM-Net isotropic ``(RRE degrees, RTE)`` from ``D = T_gt^{-1} T_est`` (ModelNet).

    RRE is the angle of ``D``'s rotation, RTE the norm of ``D``'s translation
    ``R_gt^T (t_est - t_gt)``. For orthonormal rotations these equal :func:`transform_errors`;
    they are kept separate because the ModelNet protocol defines them this way (and gt matrices
    that are not exactly orthonormal give slightly different values).
    """
    a = as_transform(T_est, "isotropic_errors", "T_est")
    b = as_transform(T_gt, "isotropic_errors", "T_gt")
    D = np.linalg.inv(b) @ a
    cos = np.clip((np.trace(D[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos))), float(np.linalg.norm(D[:3, 3]))

"""Hand-crafted correspondences: Open3D FPFH descriptors + mutual nearest neighbours in feature
space, so FSR / RANSAC can run with no learned model. Open3D (the ``open3d`` extra) is
imported lazily."""

from __future__ import annotations

import numpy as np

from ._inputs import as_real, f64

__all__ = ["fpfh_correspondences", "fpfh_features"]


def fpfh_features(
    points, voxel_size: float, normal_radius_factor: float = 2.0, feature_radius_factor: float = 5.0
) -> tuple[np.ndarray, np.ndarray]:
    """Voxel-downsample ``points (N, 3)`` at ``voxel_size`` and compute FPFH (Open3D's
    registration-tutorial settings: normals within 2 v (30 nn), FPFH within 5 v (100 nn)).

    Returns:
        ``(points (M, 3) float64, feats (M, 33) float32)``, features L2-normalised.
    Raises:
        MissingExtraError: Open3D is not installed (``pip install "oaaformer[open3d]"``).
    """
    from oaaformer.errors import require_extra

    o3d = require_extra("open3d", "fpfh_features (FPFH descriptors)")
    v = as_real(voxel_size, "fpfh_features", "voxel_size")
    pts = f64(points, "fpfh_features", "points", (None, 3))
    if not np.isfinite(pts).all():
        raise ValueError("fpfh_features: points must have finite values, got NaN or Inf")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(v)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius_factor * v, max_nn=30))
    f = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=feature_radius_factor * v, max_nn=100)
    )
    feats = np.array(f.data, dtype=np.float64).T  # a copy: Open3D's buffer is read-only
    feats /= np.maximum(np.linalg.norm(feats, axis=1, keepdims=True), 1e-12)
    return np.asarray(pcd.points, dtype=np.float64), feats.astype(np.float32)


def fpfh_correspondences(src_points, ref_points, voxel_size: float, mutual: bool = True):
    """FPFH correspondences between two clouds.

    Both clouds are voxel-downsampled at ``voxel_size``, described by FPFH (see
    :func:`fpfh_features`) and matched by nearest neighbour in feature space; with ``mutual``
    only pairs that are each other's nearest neighbour are kept.

    Args:
        src_points: ``(N, 3)`` source cloud; ref_points: ``(M, 3)`` reference cloud.
        voxel_size: downsampling voxel (m); radii scale with it (3DMatch: 0.025-0.05).
        mutual: keep mutual nearest neighbours only.
    Returns:
        ``(src_corr (K,3) float64, ref_corr (K,3) float64, src_feats (K,33) float32,
        ref_feats (K,33) float32)``, features L2-normalised, ordered by source point.
    """
    from scipy.spatial import cKDTree

    sp, sf = fpfh_features(src_points, voxel_size)
    rp, rf = fpfh_features(ref_points, voxel_size)
    if len(sp) == 0 or len(rp) == 0:
        e3, e33 = np.zeros((0, 3)), np.zeros((0, 33), np.float32)
        return e3, e3.copy(), e33, e33.copy()
    _, s2r = cKDTree(rf).query(sf, k=1, workers=-1)
    if mutual:
        _, r2s = cKDTree(sf).query(rf, k=1, workers=-1)
        keep = np.flatnonzero(r2s[s2r] == np.arange(len(sp)))
    else:
        keep = np.arange(len(sp))
    j = s2r[keep]
    return sp[keep], rp[j], sf[keep], rf[j]

"""RANSAC baseline: a thin wrapper over Open3D's ``registration_ransac_based_on_correspondence``.
Open3D (the ``open3d`` extra) is imported lazily."""

from __future__ import annotations

import time

import numpy as np

from ._inputs import as_int, as_real, f64
from ._interruptible import call_interruptibly
from .result import STATUS_FAILED, STATUS_OK, RegistrationResult
from .svd import weighted_svd

__all__ = ["ransac"]


def ransac(
    src_corr,
    ref_corr,
    inlier_threshold: float,
    max_iterations: int = 50000,
    confidence: float = 0.999,
    seed: int | None = None,
    *,
    ransac_n: int = 3,
    checkers: bool = False,
    edge_length: float = 0.9,
) -> RegistrationResult:
    """Open3D RANSAC on given correspondences ``(i, i)``.

    Args:
        src_corr, ref_corr: ``(N, 3)`` matched points (numpy or CPU torch).
        inlier_threshold: Open3D's ``max_correspondence_distance`` (m): inlier radius of its
            hypothesis scoring and of the returned mask (3DMatch 0.05, KITTI 0.3).
        max_iterations: iteration cap (50,000 = "RANSAC-50k").
        confidence: Open3D's early-stop confidence (0.999 here; the paper's protocol uses 1.0,
            where Open3D never stops early).
        seed: seeds Open3D's global RNG (``o3d.utility.random.seed``) for reproducibility;
            Open3D's multi-threaded loop may still vary between runs.
        ransac_n: points per minimal sample (3; KITTI 4).
        checkers: add Open3D's edge-length (``edge_length``) and distance
            (``inlier_threshold``) correspondence checkers, which reject bad samples before
            fitting (much faster; not the paper's protocol).
        edge_length: similarity threshold of the edge-length checker.
    Returns:
        :class:`RegistrationResult` (``method="ransac"``); ``num_hypotheses`` is the cap
        (Open3D does not report the iterations it ran). Fewer than ``ransac_n`` correspondences
        or no consensus: identity, ``success=False``, status 2. So is degenerate geometry, as
        in FSR: when all correspondences, or the inliers of the best hypothesis, are collinear
        or coincident (the weighted SVD's test), the rotation about that line or point is
        undetermined and any pose RANSAC picked would be arbitrary.
    Raises:
        MissingExtraError: Open3D is not installed (``pip install "oaaformer[open3d]"``).
    """
    from oaaformer.errors import require_extra

    t0 = time.perf_counter()
    func = "ransac"
    o3d = require_extra("open3d", "the RANSAC estimator")
    src = f64(src_corr, func, "src_corr", (None, 3))
    n = len(src)
    ref = f64(ref_corr, func, "ref_corr", (n, 3))
    thr = as_real(inlier_threshold, func, "inlier_threshold")
    iters = as_int(max_iterations, func, "max_iterations", minimum=1)
    conf = as_real(confidence, func, "confidence")
    if conf > 1.0:
        raise ValueError(f"ransac: confidence must be in (0, 1], got {conf}")
    rn = as_int(ransac_n, func, "ransac_n", minimum=3)
    el = as_real(edge_length, func, "edge_length")
    for name, a in (("src_corr", src), ("ref_corr", ref)):
        if not np.isfinite(a).all():
            raise ValueError(f"ransac: {name} must have finite values, got NaN or Inf")

    def failed(msg: str) -> RegistrationResult:
        return RegistrationResult(
            np.eye(4), 0, np.zeros(n, bool), 0, n, False, STATUS_FAILED, time.perf_counter() - t0, "ransac", msg
        )

    if n < rn:
        return failed(f"fewer than ransac_n={rn} correspondences (got {n})")
    if not _well_posed(src, ref):
        return failed(
            "degenerate input: the correspondences are collinear or coincident (the rotation is undetermined)"
        )
    reg = o3d.pipelines.registration
    if seed is not None:
        o3d.utility.random.seed(as_int(seed, func, "seed", minimum=0))
    ps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    pr = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ref))
    corr = o3d.utility.Vector2iVector(np.repeat(np.arange(n, dtype=np.int32)[:, None], 2, axis=1))
    check = (
        [reg.CorrespondenceCheckerBasedOnEdgeLength(el), reg.CorrespondenceCheckerBasedOnDistance(thr)]
        if checkers
        else []
    )
    # in a worker thread, so that Ctrl-C stops a minutes-long RANSAC-50k at once
    res = call_interruptibly(
        reg.registration_ransac_based_on_correspondence,
        ps,
        pr,
        corr,
        thr,
        reg.TransformationEstimationPointToPoint(False),
        rn,
        check,
        reg.RANSACConvergenceCriteria(iters, conf),
    )
    if len(res.correspondence_set) < rn:
        return failed("no hypothesis reached ransac_n inliers")
    T = np.asarray(res.transformation, dtype=np.float64)
    mask = np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - ref, axis=1) < thr
    if mask.sum() < rn or not _well_posed(src[mask], ref[mask]):
        return failed(
            f"degenerate consensus: the {int(mask.sum())} inliers of the best hypothesis are "
            f"collinear or coincident (the rotation is undetermined)"
        )
    return RegistrationResult(T, int(mask.sum()), mask, iters, n, True, STATUS_OK, time.perf_counter() - t0, "ransac")


def _well_posed(src: np.ndarray, ref: np.ndarray) -> bool:
    """False when a rigid fit of these correspondences is degenerate (weighted_svd's test:
    ``S_2 <= 1e-9 S_1`` of the cross-covariance, i.e. collinear or coincident points)."""
    if len(src) < 3:
        return False
    _, ok = weighted_svd(src, ref, return_ok=True, num_threads=1)
    return bool(ok)

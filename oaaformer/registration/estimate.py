"""``estimate_transform``: one entry point for the four pose estimators, used by the
model (``OAAFormer.estimate``) and the evaluation."""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from ._inputs import f64, is_torch, to_host
from .result import STATUS_FAILED, STATUS_OK, RegistrationResult

__all__ = ["estimate_transform", "ESTIMATORS"]

# the pose estimators by name; the command lines, the register API and the evaluation use this list
ESTIMATORS = ("fsr", "lgr", "svd", "ransac")


def _inliers(T: np.ndarray, src: np.ndarray, ref: np.ndarray, radius: float) -> np.ndarray:
    return np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - ref, axis=1) < radius


def estimate_transform(
    method: str, src_corr, ref_corr, scores=None, src_feats=None, ref_feats=None, corr_patch=None, cfg_pose=None
) -> RegistrationResult:
    """Pose from correspondences with ``method``.

    Args:
        method: ``fsr`` (options ``cfg_pose.fsr``), ``lgr`` (needs
            ``corr_patch``), ``svd`` (on the top ``svd_top_n`` by score, weighted by the
            scores) or ``ransac`` (Open3D, ``ransac_*`` options).
        src_corr, ref_corr: ``(K, 3)`` correspondences (numpy or torch on any device).
        scores: ``(K,)`` confidences or None (``svd`` then uses uniform weights).
        src_feats, ref_feats: ``(K, D)`` endpoint features for FSR, or None.
        corr_patch: ``(K,) int64`` coarse-match id per correspondence (LGR).
        cfg_pose: :class:`oaaformer.config.schema.PoseConfig` (None: the defaults).
    Returns:
        :class:`RegistrationResult`; ``.transform`` is ``(4, 4) float64`` (also available as
        ``.transformation``). Inlier masks use ``cfg_pose.acceptance_radius`` except for
        RANSAC (``ransac_distance``) and LGR (``cfg_pose.lgr_acceptance_radius`` when set).
    """
    from oaaformer.config.schema import PoseConfig

    cfg = PoseConfig() if cfg_pose is None else cfg_pose
    if method not in ESTIMATORS:
        raise ValueError(f"estimate_transform: method must be one of {ESTIMATORS}, got {method!r}")
    tau = float(cfg.acceptance_radius)
    if method == "lgr":
        return _lgr(src_corr, ref_corr, scores, corr_patch, cfg)
    src_corr, ref_corr, scores = to_host(src_corr), to_host(ref_corr), to_host(scores)
    src_feats, ref_feats = to_host(src_feats), to_host(ref_feats)
    if method == "fsr":
        from .fsr import fsr

        return fsr(
            src_corr, ref_corr, scores, src_feats, ref_feats, acceptance_radius=tau, **dataclasses.asdict(cfg.fsr)
        )
    if method == "ransac":
        from .ransac import ransac

        return ransac(
            src_corr,
            ref_corr,
            cfg.ransac_distance,
            cfg.ransac_iterations,
            cfg.ransac_confidence,
            ransac_n=cfg.ransac_n,
            checkers=bool(cfg.ransac_checkers),
        )
    # svd: the paper's "weighted SVD" row (top-N by score, weighted by the scores)
    t0 = time.perf_counter()
    func = "estimate_transform"
    src = f64(src_corr, func, "src_corr", (None, 3))
    n = len(src)
    ref = f64(ref_corr, func, "ref_corr", (n, 3))
    w = np.ones(n) if scores is None else f64(scores, func, "scores", (n,))
    top = np.argsort(-w, kind="stable")[: max(int(cfg.svd_top_n), 0) or n]
    from .svd import weighted_svd

    T, ok = weighted_svd(src[top], ref[top], w[top], return_ok=True)
    mask = _inliers(T, src, ref, tau) if ok else np.zeros(n, bool)
    return RegistrationResult(
        T,
        int(mask.sum()),
        mask,
        1,
        n,
        bool(ok),
        STATUS_OK if ok else STATUS_FAILED,
        time.perf_counter() - t0,
        "svd",
        "" if ok else "degenerate weighted SVD (identity)",
    )


def _lgr(src_corr, ref_corr, scores, corr_patch, cfg) -> RegistrationResult:
    import torch

    from .lgr import lgr

    t0 = time.perf_counter()
    if corr_patch is None:
        raise ValueError("estimate_transform: method 'lgr' needs corr_patch (the coarse match of each correspondence)")

    def tensor(x: Any, dtype: torch.dtype | None = None):
        t = x.detach() if is_torch(x) else torch.as_tensor(np.asarray(x))
        return t if dtype is None else t.to(dtype)

    src = tensor(src_corr)
    device = src.device
    dtype = torch.float64  # the SVDs in float64 (docs/design.md, Conventions), whatever the model's precision
    src = src.to(dtype)
    ref = tensor(ref_corr, dtype).to(device)
    n = src.shape[0]
    w = torch.ones(n, dtype=dtype, device=device) if scores is None else tensor(scores, dtype).to(device)
    patch = tensor(corr_patch, torch.int64).to(device)
    tau = float(cfg.acceptance_radius if cfg.lgr_acceptance_radius is None else cfg.lgr_acceptance_radius)
    T, n_hyp = lgr(
        ref,
        src,
        w,
        patch,
        acceptance_radius=tau,
        refine_steps=int(cfg.lgr_refine_steps),
        min_local_correspondences=int(cfg.lgr_min_local_correspondences),
        return_num_hypotheses=True,
    )
    T = T.double().cpu().numpy()
    s, r = src.double().cpu().numpy(), ref.double().cpu().numpy()
    mask = _inliers(T, s, r, tau)
    failed = n < 3 or np.array_equal(T, np.eye(4))
    return RegistrationResult(
        T,
        int(mask.sum()),
        mask,
        n_hyp,
        n,
        not failed,
        STATUS_FAILED if failed else STATUS_OK,
        time.perf_counter() - t0,
        "lgr",
        "no usable correspondences (identity)" if failed else "",
    )

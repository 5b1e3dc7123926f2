"""GeoTransformer's local-to-global registration (LGR).

1. one weighted SVD (weights = scores) per coarse match with >= ``min_local_correspondences``
   correspondences (all patches batched);
2. each local hypothesis is scored on all correspondences by its inlier count
   (``|R p + t - q| < acceptance_radius``); the best wins (ties: the lowest patch id);
3. ``refine_steps`` weighted SVDs on all correspondences with weights
   ``scores * [residual < acceptance_radius]``, the first with the winner's inlier mask;
4. no patch with enough correspondences: start from a weighted SVD on all of them.

The inputs come to the host once: the grouping and every 3x3 solve run there (the C++ weighted
SVD, float64), and only step 2, which scores up to ``max_coarse`` hypotheses on thousands of
correspondences, runs on the inputs' device. On a GPU this leaves about 50 dispatched ops and one
transfer each way of the roughly 800 ops and 18 device waits that six batched GPU SVDs and
their checks took (``tools/count_ops.py --inference --gpu-path``).
"""

from __future__ import annotations

__all__ = ["lgr"]


def _residuals(T, src, ref):
    """``(H, 4, 4)`` hypotheses, ``(K, 3)`` points -> ``(H, K)`` residual norms."""
    moved = src[None] @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
    return (moved - ref[None]).norm(dim=-1)


def lgr(
    ref_corr_points,
    src_corr_points,
    corr_scores,
    corr_patch,
    acceptance_radius: float = 0.1,
    refine_steps: int = 5,
    min_local_correspondences: int = 3,
    return_num_hypotheses: bool = False,
):
    """Local-to-global registration.

    Args:
        ref_corr_points: ``(K, 3)`` reference points of the correspondences (torch).
        src_corr_points: ``(K, 3)`` source points.
        corr_scores: ``(K,)`` confidences (weights of every SVD).
        corr_patch: ``(K,) int64`` coarse-match id of each correspondence.
        acceptance_radius: ``tau_lgr`` (3DMatch 0.1, KITTI 0.6, ModelNet 0.1).
        refine_steps: global weighted-SVD refinements (GeoTransformer: 5 solves).
        min_local_correspondences: patches with fewer correspondences give no hypothesis.
        return_num_hypotheses: also return the number of patches that gave a local hypothesis.
    Returns:
        ``(4, 4)`` torch transform mapping src onto ref (the inputs' dtype and device); the
        identity for fewer than 3 correspondences or degenerate geometry. With
        ``return_num_hypotheses``: ``(T, num_hypotheses)``.
    """
    import numpy as np
    import torch

    from .confidence import residuals
    from .svd import weighted_svd

    func = "lgr"
    for name, x in (
        ("ref_corr_points", ref_corr_points),
        ("src_corr_points", src_corr_points),
        ("corr_scores", corr_scores),
        ("corr_patch", corr_patch),
    ):
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{func}: {name} must be a torch tensor, got {type(x).__name__}")
    ref, src = ref_corr_points, src_corr_points
    K = src.shape[0] if src.dim() == 2 else -1
    if src.dim() != 2 or src.shape[1] != 3 or ref.shape != src.shape:
        raise ValueError(
            f"{func}: src_corr_points and ref_corr_points must both be (K, 3), got "
            f"{tuple(src.shape)} and {tuple(ref.shape)}"
        )
    if corr_scores.shape != (K,) or corr_patch.shape != (K,):
        raise ValueError(
            f"{func}: corr_scores and corr_patch must be (K,) = ({K},), got "
            f"{tuple(corr_scores.shape)} and {tuple(corr_patch.shape)}"
        )
    if corr_patch.dtype not in (torch.int64, torch.int32):
        raise TypeError(f"{func}: corr_patch must be int64, got {corr_patch.dtype}")
    if not acceptance_radius > 0:
        raise ValueError(f"{func}: acceptance_radius must be > 0, got {acceptance_radius}")
    dtype, device = src.dtype, src.device
    # one transfer of everything the host needs (float64 holds the patch ids exactly)
    columns = (src, ref, corr_scores[:, None], corr_patch[:, None])
    host = torch.cat([t.detach().double() for t in columns], 1).cpu().numpy()
    if not np.isfinite(host[:, :7]).all():
        raise ValueError(f"{func}: points and scores must have finite values, got NaN or Inf")
    s, r, w, patch_ids = host[:, :3], host[:, 3:6], host[:, 6], host[:, 7].astype(np.int64)

    def done(T, num_hypotheses=0):
        T = torch.from_numpy(np.ascontiguousarray(T)).to(device=device, dtype=dtype)
        return (T, num_hypotheses) if return_num_hypotheses else T

    if K < 3:
        return done(np.eye(4))

    def inliers(T):
        return residuals(s, r, T) < acceptance_radius

    best_T = None
    _, inverse, counts = np.unique(patch_ids, return_inverse=True, return_counts=True)
    valid = counts >= min_local_correspondences
    num_hypotheses = int(valid.sum())
    if num_hypotheses:
        # every patch's correspondences in a zero-padded (P, C, 3) batch
        P, C = counts.shape[0], int(counts.max())
        order = np.argsort(inverse, kind="stable")
        group = inverse[order]
        slot = np.arange(K) - (np.cumsum(counts) - counts)[group]
        src_b, ref_b, w_b = np.zeros((P, C, 3)), np.zeros((P, C, 3)), np.zeros((P, C))
        src_b[group, slot], ref_b[group, slot], w_b[group, slot] = s[order], r[order], w[order]
        T_loc, ok = weighted_svd(src_b[valid], ref_b[valid], w_b[valid], return_ok=True)
        T_loc = T_loc[ok]  # patch order kept: the first maximum below is the lowest patch id
        if T_loc.shape[0]:
            T_dev = torch.from_numpy(T_loc).to(device=device, dtype=dtype)
            count = (_residuals(T_dev, src.detach(), ref.detach()) < acceptance_radius).sum(dim=1)
            best_T = T_loc[int(torch.argmax(count))]
    if best_T is None:
        best_T, ok = weighted_svd(s, r, w, return_ok=True)
        if not ok:
            return done(np.eye(4), num_hypotheses)
    T, mask = best_T, inliers(best_T)
    for _ in range(int(refine_steps)):
        T_new, ok = weighted_svd(s, r, w * mask, return_ok=True)
        if not ok:
            break
        T = T_new
        mask = inliers(T)
    return done(T, num_hypotheses)

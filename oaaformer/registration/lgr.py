"""GeoTransformer's local-to-global registration (LGR), in torch (any device).

1. one weighted SVD (weights = scores) per coarse match with >= ``min_local_correspondences``
   correspondences (all patches batched);
2. each local hypothesis is scored on all correspondences by its inlier count
   (``|R p + t - q| < acceptance_radius``); the best wins (ties: the lowest patch id);
3. ``refine_steps`` weighted SVDs on all correspondences with weights
   ``scores * [residual < acceptance_radius]``, the first with the winner's inlier mask;
4. no patch with enough correspondences: start from a weighted SVD on all of them.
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
    Returns:
        ``(4, 4)`` torch transform mapping src onto ref (the inputs' dtype and device); the
        identity for fewer than 3 correspondences or degenerate geometry.
    """
    import torch

    from .svd import weighted_svd_torch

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
    if not (torch.isfinite(src).all() and torch.isfinite(ref).all() and torch.isfinite(corr_scores).all()):
        raise ValueError(f"{func}: points and scores must have finite values, got NaN or Inf")
    if not acceptance_radius > 0:
        raise ValueError(f"{func}: acceptance_radius must be > 0, got {acceptance_radius}")
    dtype, device = src.dtype, src.device
    scores = corr_scores.to(dtype)
    eye = torch.eye(4, dtype=dtype, device=device)
    if K < 3:
        return eye

    best_T = None
    patches, inverse, counts = torch.unique(corr_patch, return_inverse=True, return_counts=True)
    valid = counts >= min_local_correspondences
    if bool(valid.any()):
        # pack every patch's correspondences into a zero-padded (P, C, 3) batch
        P, C = patches.numel(), int(counts.max())
        order = torch.argsort(inverse, stable=True)
        group = inverse[order]
        starts = torch.cumsum(counts, 0) - counts
        slot = torch.arange(K, device=device) - starts[group]
        src_b = torch.zeros(P, C, 3, dtype=dtype, device=device)
        ref_b = torch.zeros_like(src_b)
        w_b = torch.zeros(P, C, dtype=dtype, device=device)
        src_b[group, slot] = src[order]
        ref_b[group, slot] = ref[order]
        w_b[group, slot] = scores[order]
        T_loc, ok = weighted_svd_torch(src_b[valid], ref_b[valid], w_b[valid], return_ok=True)
        inl = _residuals(T_loc, src, ref) < acceptance_radius  # (P', K)
        count = torch.where(ok, inl.sum(dim=1), torch.full_like(ok, -1, dtype=torch.long))
        if int(count.max()) >= 0:
            best = int(torch.argmax(count))  # first maximum: the lowest patch id
            best_T, mask = T_loc[best], inl[best]
    if best_T is None:
        best_T, ok = weighted_svd_torch(src, ref, scores, return_ok=True)
        if not bool(ok):
            return eye
        mask = _residuals(best_T[None], src, ref)[0] < acceptance_radius
    T = best_T
    for _ in range(int(refine_steps)):
        T_new, ok = weighted_svd_torch(src, ref, scores * mask.to(dtype), return_ok=True)
        if not bool(ok):
            break
        T = T_new
        mask = _residuals(T[None], src, ref)[0] < acceptance_radius
    return T

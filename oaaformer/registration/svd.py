"""Weighted rigid fit (Kabsch / Arun): float64 C++ (``weighted_svd``) and batched
differentiable torch (``weighted_svd_torch``, used inside the network).

Both follow the same steps: weights below 0 are zeroed, ``w <- w / (sum(w) + eps)``; centroids
and ``H = sum w (p - p̄)(q - q̄)^T = U S V^T``; ``R = V diag(1, 1, s) U^T`` with
``s = sign det(V U^T)`` and ``sign(0) := +1``; ``t = q̄ - R p̄``. A fit is degenerate (identity,
``ok = False``) if ``sum(w) < 1e-8``, fewer than 3 weights are > 0, or ``S_2 <= 1e-9 S_1``
(collinear or coincident points).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._inputs import array_kind, as_real, f64, f64_opt, is_torch, num_threads_arg

__all__ = ["weighted_svd", "weighted_svd_torch"]


def weighted_svd(
    src: Any,
    ref: Any,
    weights: Any = None,
    *,
    eps: float = 1e-5,
    return_ok: bool = False,
    num_threads: int | None = None,
):
    """Weighted least-squares rigid transform mapping ``src`` onto ``ref`` (float64, C++).

    Args:
        src: ``(N, 3)`` or batched ``(B, N, 3)`` source points (numpy or CPU torch).
        ref: same shape as ``src``, the corresponding reference points.
        weights: ``(N,)`` / ``(B, N)`` non-negative weights, or None (all ones). Negative
            weights are treated as 0.
        eps: the weight normaliser (``w / (sum w + eps)``; GeoTransformer's 1e-5).
        return_ok: also return ``ok`` (bool, or ``(B,)`` bool): False for a degenerate fit.
        num_threads: batch parallelism (default ``oaaformer.ops.get_num_threads()``); results
            do not depend on it.
    Returns:
        ``(4, 4)`` (or ``(B, 4, 4)``) float64 transform, the identity where degenerate; numpy
        for numpy input, a torch tensor for torch input. ``(T, ok)`` with ``return_ok``.
    Raises:
        TypeError / ValueError: wrong types, shapes, or NaN/Inf values.
    """
    func = "weighted_svd"
    kind = array_kind(src, func, "src")
    ndim = getattr(src, "ndim", None)
    if ndim not in (2, 3):
        raise ValueError(f"{func}: src must be (N, 3) or (B, N, 3), got shape {tuple(getattr(src, 'shape', ()))}")
    batched = ndim == 3
    shape = (None, None, 3) if batched else (None, 3)
    s = f64(src, func, "src", shape)
    r = f64(ref, func, "ref", s.shape)
    w = f64_opt(weights, func, "weights", s.shape[:-1])
    eps = as_real(eps, func, "eps", positive=False)
    if eps < 0:
        raise ValueError(f"{func}: eps must be >= 0, got {eps}")
    from oaaformer.ops._ext_loader import ext

    if not batched:
        s, r = s[None], r[None]
        w = None if w is None else w[None]
    T, ok = ext().weighted_svd(s, r, w, eps, num_threads_arg(num_threads, func))
    if not batched:
        T, ok = T[0], bool(ok[0])
    if kind == "torch":
        import torch

        T = torch.from_numpy(np.ascontiguousarray(T))
        ok = torch.from_numpy(ok) if batched else ok
    return (T, ok) if return_ok else T


def weighted_svd_torch(src, ref, weights=None, eps: float = 1e-5, return_ok: bool = False):
    """Batched, differentiable weighted Kabsch in torch (any device, the input's dtype).

    Args:
        src: ``(B, N, 3)`` (or ``(N, 3)``) source points.
        ref: same shape, reference points.
        weights: ``(B, N)`` (or ``(N,)``) weights, None for all ones; negatives count as 0.
        eps: normaliser ``w / (sum w + eps)``.
        return_ok: also return ``ok (B,) bool``.
    Returns:
        ``(B, 4, 4)`` (or ``(4, 4)``) transform mapping src onto ref. Degenerate items get the
        identity with zero gradient (their SVD runs on a fixed well-conditioned matrix so the
        backward pass never produces NaN).
    """
    import torch

    func = "weighted_svd_torch"
    if not (is_torch(src) and is_torch(ref)):
        raise TypeError(f"{func}: src and ref must be torch tensors, got {type(src).__name__} and {type(ref).__name__}")
    squeeze = src.dim() == 2
    if squeeze:
        src, ref = src[None], ref[None]
        weights = None if weights is None else weights[None]
    if src.dim() != 3 or src.shape[-1] != 3 or ref.shape != src.shape:
        raise ValueError(f"{func}: src and ref must both be (B, N, 3), got {tuple(src.shape)} and {tuple(ref.shape)}")
    B, N, _ = src.shape
    if weights is None:
        weights = torch.ones(B, N, dtype=src.dtype, device=src.device)
    if weights.shape != (B, N):
        raise ValueError(f"{func}: weights must be (B, N) = {(B, N)}, got {tuple(weights.shape)}")
    w = torch.where(weights > 0, weights, torch.zeros_like(weights)).to(src.dtype)
    wsum = w.sum(dim=1, keepdim=True)  # (B, 1)
    wn = (w / (wsum + eps)).unsqueeze(-1)  # (B, N, 1)
    p_bar = (wn * src).sum(dim=1, keepdim=True)  # (B, 1, 3)
    q_bar = (wn * ref).sum(dim=1, keepdim=True)
    H = ((src - p_bar) * wn).transpose(1, 2) @ (ref - q_bar)  # (B, 3, 3)
    with torch.no_grad():
        sv = torch.linalg.svdvals(H.double())
        ok = (wsum[:, 0] >= 1e-8) & ((w > 0).sum(dim=1) >= 3) & (sv[:, 1] > 1e-9 * sv[:, 0])
    safe = torch.diag(torch.tensor([3.0, 2.0, 1.0], dtype=src.dtype, device=src.device))
    H = torch.where(ok[:, None, None], H, safe.expand(B, 3, 3))
    U, _, Vh = torch.linalg.svd(H)
    V = Vh.transpose(1, 2)
    det = torch.linalg.det(V @ U.transpose(1, 2))
    s = torch.where(det < 0, -torch.ones_like(det), torch.ones_like(det))  # sign(0) := +1
    D = torch.diag_embed(torch.stack([torch.ones_like(s), torch.ones_like(s), s], dim=-1))
    R = V @ D @ U.transpose(1, 2)
    t = q_bar.transpose(1, 2) - R @ p_bar.transpose(1, 2)  # (B, 3, 1)
    eye3 = torch.eye(3, dtype=src.dtype, device=src.device).expand(B, 3, 3)
    R = torch.where(ok[:, None, None], R, eye3)
    t = torch.where(ok[:, None, None], t, torch.zeros_like(t))
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=src.dtype, device=src.device)
    T = torch.cat([torch.cat([R, t], dim=2), bottom.expand(B, 1, 4)], dim=1)
    if squeeze:
        T, ok = T[0], ok[0]
    return (T, ok) if return_ok else T

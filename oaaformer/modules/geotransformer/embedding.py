"""Geometric structure embedding (SPEC §4.1), computable for all rows or for a block of rows.

``r_ij = W_D e(rho_ij) + max_m W_A e(alpha^m_ij)`` with ``rho_ij = |x_i - x_j| / sigma_d`` and
``alpha^m_ij = angle(x_m - x_i, x_j - x_i) * 180 / (pi sigma_a)`` over the k_a nearest neighbours
``x_m`` of ``x_i`` (itself excluded; distance ties go to the lower index). ``e`` is the interleaved
sinusoidal code ``[sin(u w_0), cos(u w_0), sin(u w_1), ...]`` with ``w_i = 10000^(-2i/d)``.

The full embedding is ``(n, n, d)``; :class:`GeometricEmbedding` can also produce it one block of
rows at a time so that large superpoint sets never hold ``(n, n, k, d)`` (or even ``(n, n, d)``).
"""
from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple

import torch
import torch.nn as nn


def sinusoidal_embedding(u: torch.Tensor, dim: int) -> torch.Tensor:
    """Interleaved sinusoidal code of ``u (*)`` -> ``(*, dim)`` (``dim`` even)."""
    if dim % 2 != 0:
        raise ValueError(f"sinusoidal_embedding: dim must be even, got {dim}")
    phase = u.unsqueeze(-1) * _frequencies(dim, u.device, u.dtype)
    return torch.stack([torch.sin(phase), torch.cos(phase)], dim=-1).reshape(*u.shape, dim)


@torch.no_grad()
def angle_knn(points: torch.Tensor, k: int, lengths: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Indices ``(n, k') int64`` of the k' = min(k, n-1) nearest other points of each point
    (self excluded, ties to the lower index). ``points (S, n, 3)`` gives ``(S, n, k')``; with
    ``lengths (S,)`` only the first ``lengths[s]`` points of cloud s can be neighbours (padding)."""
    if points.dim() == 2:
        return angle_knn(points.unsqueeze(0), k)[0]
    S, n = points.shape[0], points.shape[1]
    k = min(k, max(n - 1, 0))
    if k == 0:
        return torch.zeros((S, n, 0), dtype=torch.long, device=points.device)
    out = []
    chunk = max(1, (1 << 24) // max(1, 3 * n * S))
    for s in range(0, n, chunk):
        d2 = ((points[:, s:s + chunk, None, :] - points[:, None, :, :]) ** 2).sum(-1)  # (S, c, n)
        rows = torch.arange(s, min(s + chunk, n), device=points.device)
        d2[:, torch.arange(rows.numel(), device=points.device), rows] = float("inf")
        if lengths is not None:
            d2.masked_fill_(torch.arange(n, device=points.device) >= lengths.view(-1, 1, 1), float("inf"))
        out.append(torch.sort(d2, dim=2, stable=True)[1][:, :, :k])
    return torch.cat(out, 1)


@torch.no_grad()
def embedding_indices(points: torch.Tensor, knn: torch.Tensor, start: int, end: int, sigma_d: float,
                      sigma_a: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """Distance and angle indices of rows ``start:end``.

    Args:
        points: ``(n, 3)`` superpoints of one cloud (or ``(S, n, 3)``, S clouds of n points).
        knn: ``(n, k)`` from :func:`angle_knn` (``(S, n, k)``).

    Returns:
        ``rho (c, n)`` and ``alpha (c, n, k)`` (already divided by sigma_d / sigma_a degrees;
        with a leading S for batched input).
    """
    if points.dim() == 2:
        rho, alpha = embedding_indices(points.unsqueeze(0), knn.unsqueeze(0), start, end, sigma_d, sigma_a)
        return rho[0], alpha[0]
    anchors = points[:, start:end]                                         # (S, c, 3)
    b = points.unsqueeze(1) - anchors.unsqueeze(2)                         # (S, c, n, 3)
    rho = torch.linalg.norm(b, dim=-1) / sigma_d
    near = torch.gather(points, 1, knn[:, start:end].reshape(points.shape[0], -1, 1).expand(-1, -1, 3))
    a = near.view(*knn[:, start:end].shape, 3) - anchors.unsqueeze(2)      # (S, c, k, 3)
    a = a.unsqueeze(2)                                                     # (S, c, 1, k, 3)
    bb = b.unsqueeze(3)                                                    # (S, c, n, 1, 3)
    sin = torch.linalg.norm(torch.linalg.cross(a, bb), dim=-1)            # (S, c, n, k)
    cos = (a * bb).sum(-1)
    alpha = torch.atan2(sin, cos) * (180.0 / (math.pi * sigma_a))
    return rho, alpha


class GeometricStructureEmbedding(nn.Module):
    """Args:
        hidden_dim: d_h (256; KITTI 128).
        sigma_d: distance temperature (0.2 m; KITTI 4.8 m).
        sigma_a: angle temperature in degrees (15).
        angle_k: k_a (3).
        reduction_a: ``max`` (SPEC) or ``mean``.
    """

    def __init__(self, hidden_dim: int, sigma_d: float, sigma_a: float, angle_k: int, reduction_a: str = "max"):
        super().__init__()
        if reduction_a not in ("max", "mean"):
            raise ValueError(f"GeometricStructureEmbedding: reduction_a must be 'max' or 'mean', got {reduction_a!r}")
        self.hidden_dim = hidden_dim
        self.sigma_d = float(sigma_d)
        self.sigma_a = float(sigma_a)
        self.angle_k = int(angle_k)
        self.reduction_a = reduction_a
        self.proj_d = nn.Linear(hidden_dim, hidden_dim)
        self.proj_a = nn.Linear(hidden_dim, hidden_dim)

    def embed(self, rho: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
        """``rho (..., n)``, ``alpha (..., n, k)`` -> ``(..., n, d_h)`` (see :class:`_EmbeddingProjection`)."""
        device_type = rho.device.type
        dtype = (torch.get_autocast_dtype(device_type) if torch.is_autocast_enabled(device_type)
                 else self.proj_d.weight.dtype)
        out = _EmbeddingProjection.apply(rho.reshape(-1), alpha.reshape(-1, alpha.shape[-1]), self.proj_d.weight,
                                         self.proj_d.bias, self.proj_a.weight, self.proj_a.bias, self.reduction_a,
                                         dtype)
        return out.view(*rho.shape, -1)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """``points (n, 3)`` -> full embedding ``(n, n, d_h)``."""
        return self.provider(points, cache=True).full()

    def provider(self, points: torch.Tensor, cache: bool) -> "GeometricEmbedding":
        return GeometricEmbedding(self, points, cache)

    def padded(self, clouds: Sequence[torch.Tensor]) -> Optional[torch.Tensor]:
        """Full embeddings of S clouds as one zero-padded batch ``(S, n_max, n_max, d_h)``, in one
        pass (a handful of kernels instead of a pass per cloud); None when a cloud has no more
        than ``angle_k`` points (its angle code has fewer neighbours: use :meth:`provider`).

        Entry ``[s, i, j]`` with ``i, j < n_s`` equals ``provider(clouds[s]).full()[i, j]``. Pad
        points (at the origin) are never angle neighbours (``angle_knn(lengths=)``); pad rows and
        columns hold finite values that a caller masks (keys) or drops (queries)."""
        if any(p.shape[0] <= self.angle_k for p in clouds):
            return None
        points = torch.nn.utils.rnn.pad_sequence([p.detach() for p in clouds], batch_first=True)  # (S, n_max, 3)
        lengths = torch.tensor([p.shape[0] for p in clouds], device=points.device)
        knn = angle_knn(points, self.angle_k, lengths)
        rho, alpha = embedding_indices(points, knn, 0, points.shape[1], self.sigma_d, self.sigma_a)
        return self.embed(rho, alpha)


def _frequencies(d: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """``w_i = 10000^(-2i/d)``, ``(d/2,)``."""
    return torch.exp(torch.arange(0, d, 2, device=device, dtype=torch.float32) * (-math.log(10000.0) / d)).to(dtype)


def _sinusoid_codes(u: torch.Tensor, d: int, dtype: torch.dtype) -> Tuple[torch.Tensor, torch.Tensor]:
    """The sin and cos halves of the interleaved code of ``u (N,)``: two ``(N, d/2)`` in ``dtype``."""
    phase = u.unsqueeze(1) * _frequencies(d, u.device, u.dtype)
    return torch.sin(phase).to(dtype), torch.cos(phase).to(dtype)


def _sinusoid_linear(u: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``Linear(e(u))`` for ``u (N,)`` -> ``(N, d_out)``: the sin and cos halves meet the even and odd
    weight columns (the same numbers as the interleaved code, which is never built)."""
    sin, cos = _sinusoid_codes(u, weight.shape[1], dtype)
    out = torch.addmm(bias.to(dtype), sin, weight[:, 0::2].t().to(dtype))
    return out.addmm_(cos, weight[:, 1::2].t().to(dtype))


def _sinusoid_weight_grad(u: torch.Tensor, grad: torch.Tensor, d_in: int) -> torch.Tensor:
    """Gradient of ``Linear(e(u))``'s weight for the output gradient ``grad (N, d_out)``: ``(d_out, d_in)``."""
    sin, cos = _sinusoid_codes(u, d_in, grad.dtype)
    out = grad.new_empty(grad.shape[1], d_in)
    out[:, 0::2] = grad.t() @ sin
    out[:, 1::2] = grad.t() @ cos
    return out


class _EmbeddingProjection(torch.autograd.Function):
    """``r = W_D e(rho) + b_D + red_m (W_A e(alpha_m) + b_A)`` (red = max or mean over the k angle
    neighbours) for ``rho (N,)``, ``alpha (N, k)`` -> ``(N, d)``, computed one neighbour at a time.

    Autograd on these ops would keep each projection's phase, sin and cos codes and both inputs of
    every maximum: ~3000 floats per entry, 9 GB for a batch of 16 object pairs (2 x 16 clouds of
    ~150 superpoints). This node keeps ``rho``, ``alpha`` and, for max, which neighbour won each
    channel (one byte), and recomputes the codes in the backward pass. Ties go to the first
    neighbour; tied neighbours of equal angle (e.g. the diagonal, where every angle is 0) have
    equal codes, so the weight gradient is the same as for any split. ``rho`` and ``alpha`` are
    geometry (no gradient). ``dtype``: the matmuls' compute dtype (autocast's, else the weights').
    """

    @staticmethod
    def forward(ctx, rho, alpha, w_d, b_d, w_a, b_a, reduction: str, dtype: torch.dtype):
        out = _sinusoid_linear(rho, w_d, b_d, dtype)
        k = alpha.shape[1]
        winner = None
        if k:
            red = _sinusoid_linear(alpha[:, 0], w_a, b_a, dtype)
            track = reduction == "max" and ctx.needs_input_grad[4]
            if track:
                winner = torch.zeros(red.shape, dtype=torch.uint8, device=red.device)
            for m in range(1, k):
                e = _sinusoid_linear(alpha[:, m], w_a, b_a, dtype)
                if reduction == "max":
                    if track:
                        winner.masked_fill_(e > red, m)
                    torch.maximum(red, e, out=red)
                else:
                    red.add_(e)
            if reduction != "max":
                red.div_(k)
            out.add_(red)
        ctx.save_for_backward(rho, alpha, winner)
        ctx.reduction, ctx.compute_dtype = reduction, dtype
        ctx.weight_dtypes = (w_d.dtype, b_d.dtype, w_a.dtype, b_a.dtype)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        rho, alpha, winner = ctx.saved_tensors
        grad = grad.to(ctx.compute_dtype)
        d_in = grad.shape[1]
        g_wd, g_bd = _sinusoid_weight_grad(rho, grad, d_in), grad.sum(0)
        g_wa = g_ba = None
        k = alpha.shape[1]
        if k:
            g_wa, g_ba = grad.new_zeros(grad.shape[1], d_in), grad.new_zeros(grad.shape[1])
            shared = grad / k  # mean: every neighbour gets the same share
            for m in range(k):
                g_m = grad.masked_fill(winner != m, 0) if ctx.reduction == "max" else shared
                g_wa += _sinusoid_weight_grad(alpha[:, m], g_m, d_in)
                g_ba += g_m.sum(0)
        grads = [g if g is None else g.to(t) for g, t in zip((g_wd, g_bd, g_wa, g_ba), ctx.weight_dtypes)]
        return (None, None, *grads, None, None)


class GeometricEmbedding:
    """Row access to one cloud's embedding: cached in full, or recomputed per block of rows.

    Args:
        module: the :class:`GeometricStructureEmbedding` (its weights).
        points: ``(n, 3)``.
        cache: compute ``(n, n, d_h)`` once (training; small n) instead of per block.
    """

    def __init__(self, module: GeometricStructureEmbedding, points: torch.Tensor, cache: bool):
        self.module = module
        self.points = points.detach()
        self.n = points.shape[0]
        self.knn = angle_knn(self.points, module.angle_k)
        self._full: Optional[torch.Tensor] = None
        if cache:
            self._full = self.rows(0, self.n, use_cache=False)

    @property
    def cached(self) -> bool:
        return self._full is not None

    def rows_per_block(self, budget_elements: int) -> int:
        """Rows per block so that a block's temporaries stay near ``budget_elements`` floats."""
        per_row = max(1, self.n * self.module.hidden_dim * 3)
        return max(1, budget_elements // per_row)

    def rows(self, start: int, end: int, use_cache: bool = True) -> torch.Tensor:
        """Embedding rows ``start:end`` -> ``(end-start, n, d_h)``."""
        if use_cache and self._full is not None:
            return self._full[start:end]
        m = self.module
        rho, alpha = embedding_indices(self.points, self.knn, start, end, m.sigma_d, m.sigma_a)
        return m.embed(rho, alpha)

    def full(self) -> torch.Tensor:
        return self._full if self._full is not None else self.rows(0, self.n)

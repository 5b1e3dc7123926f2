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
    omega = torch.exp(torch.arange(0, dim, 2, device=u.device, dtype=torch.float32)
                      * (-math.log(10000.0) / dim)).to(u.dtype)           # (dim/2,)
    phase = u.unsqueeze(-1) * omega
    return torch.stack([torch.sin(phase), torch.cos(phase)], dim=-1).reshape(*u.shape, dim)


@torch.no_grad()
def angle_knn(points: torch.Tensor, k: int) -> torch.Tensor:
    """Indices ``(n, k') int64`` of the k' = min(k, n-1) nearest other points of each point
    (self excluded, ties to the lower index). ``points (S, n, 3)`` gives ``(S, n, k')``."""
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

    @staticmethod
    def _project(linear: nn.Linear, u: torch.Tensor) -> torch.Tensor:
        """``linear(sinusoidal_embedding(u, d))`` without building the interleaved code: the sin and
        cos halves meet the even and odd weight columns (same numbers, no (c, n, d) copy)."""
        d = linear.in_features
        omega = torch.exp(torch.arange(0, d, 2, device=u.device, dtype=torch.float32)
                          * (-math.log(10000.0) / d)).to(u.dtype)
        phase = u.unsqueeze(-1) * omega
        w = linear.weight
        return torch.addmm(linear.bias, torch.sin(phase).reshape(-1, d // 2), w[:, 0::2].t()).add_(
            torch.cos(phase).reshape(-1, d // 2) @ w[:, 1::2].t()).reshape(*u.shape, -1)

    def embed(self, rho: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
        """``rho (c, n)``, ``alpha (c, n, k)`` -> ``(c, n, d_h)``."""
        out = self._project(self.proj_d, rho)
        if alpha.shape[-1] == 0:
            return out
        red = None
        for m in range(alpha.shape[-1]):  # one neighbour at a time: never (c, n, k, d) at once
            e = self._project(self.proj_a, alpha[..., m])
            if red is None:
                red = e
            elif self.reduction_a == "max":
                red = torch.maximum(red, e)
            else:
                red = red + e
        if self.reduction_a == "mean":
            red = red / alpha.shape[-1]
        return out + red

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
        points sit together far away (``1e6``), so no real point takes one as an angle neighbour;
        pad rows and columns hold finite values that a caller masks (keys) or drops (queries)."""
        if any(p.shape[0] <= self.angle_k for p in clouds):
            return None
        n_max = max(p.shape[0] for p in clouds)
        points = clouds[0].new_full((len(clouds), n_max, 3), 1e6)
        for s, p in enumerate(clouds):
            points[s, :p.shape[0]] = p.detach()
        knn = angle_knn(points, self.angle_k)
        rho, alpha = embedding_indices(points, knn, 0, n_max, self.sigma_d, self.sigma_a)
        return self.embed(rho, alpha)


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

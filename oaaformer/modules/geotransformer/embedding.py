"""Geometric structure embedding (GeoTransformer's, used by the coarse level of paper Sec. 3.2),
computable for all rows or for a block of rows.

``r_ij = W_D e(rho_ij) + max_m W_A e(alpha^m_ij)`` with ``rho_ij = |x_i - x_j| / sigma_d`` and
``alpha^m_ij = angle(x_m - x_i, x_j - x_i) * 180 / (pi sigma_a)`` over the k_a nearest neighbours
``x_m`` of ``x_i`` (itself excluded; distance ties go to the lower index). ``e`` is the interleaved
sinusoidal code ``[sin(u w_0), cos(u w_0), sin(u w_1), ...]`` with ``w_i = 10000^(-2i/d)``.

The full embedding is ``(n, n, d)``; :class:`GeometricEmbedding` can also produce it one block of
rows at a time so that large superpoint sets never hold ``(n, n, k, d)`` (or even ``(n, n, d)``).

Table path (speed; the formula above is GeoTransformer's, this evaluation is ours). Both terms are
functions of one scalar: ``f_D(rho) = W_D e(rho) + b_D`` and ``f_A(alpha) = W_A e(alpha) + b_A`` are
smooth curves in R^d. :class:`EmbeddingTables` evaluates them once per forward on a uniform grid
(``rho`` in ``[0, rho_max]`` with rho_max the clouds' bounding-box diagonal / sigma_d, ``alpha`` in
``[0, 180 / sigma_a]``) and every entry interpolates linearly between two grid rows (one
``embedding_bag`` of two rows per term and neighbour) instead of a sin/cos code and a d x d product.
The step ``h`` is chosen from the weights so that the interpolation error stays below ``tol``:
for ``f(u) = sum_i a_i sin(w_i u) + b_i cos(w_i u)`` the error of linear interpolation is at most
``h^2 / 8 max|f''|`` and ``|f_c''| <= M2_c = sum_i w_i^2 sqrt(a_ci^2 + b_ci^2)``, so
``h = sqrt(8 tol / max_c M2_c)`` bounds each term by ``tol``; the max over neighbours is
1-Lipschitz in the sup norm, so ``|r_table - r_exact| <= 2 tol`` per entry (plus rounding: ~1e-6 in
float32, the exact float32 path's own error). Gradients reach W_D, b_D, W_A, b_A through the
tables (the table rows are ordinary autograd outputs of the weights; :class:`_TableLookup` returns
their gradient). ``cfg.coarse.embedding_table``: ``inference`` (default: the table on the CPU when
no gradient is needed, the exact path in training and on other devices), ``always`` or ``off``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

TABLE_MODES = ("inference", "always", "off")


class _Auto:
    def __repr__(self) -> str:
        return "AUTO"


AUTO = _Auto()  # provider(tables=AUTO): build the tables of this cloud (or None) from the module's mode
TABLE_CHUNK = 4096  # entries per lookup chunk: the chunk's (c, d) temporaries stay in cache


def sinusoidal_embedding(u: torch.Tensor, dim: int) -> torch.Tensor:
    """Interleaved sinusoidal code of ``u (*)`` -> ``(*, dim)`` (``dim`` even)."""
    if dim % 2 != 0:
        raise ValueError(f"sinusoidal_embedding: dim must be even, got {dim}")
    phase = u.unsqueeze(-1) * _frequencies(dim, u.device, u.dtype)
    return torch.stack([torch.sin(phase), torch.cos(phase)], dim=-1).reshape(*u.shape, dim)


@torch.no_grad()
def angle_knn(points: torch.Tensor, k: int, lengths: torch.Tensor | None = None) -> torch.Tensor:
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
        d2 = ((points[:, s : s + chunk, None, :] - points[:, None, :, :]) ** 2).sum(-1)  # (S, c, n)
        rows = torch.arange(s, min(s + chunk, n), device=points.device)
        d2[:, torch.arange(rows.numel(), device=points.device), rows] = float("inf")
        if lengths is not None:
            d2.masked_fill_(torch.arange(n, device=points.device) >= lengths.view(-1, 1, 1), float("inf"))
        out.append(torch.sort(d2, dim=2, stable=True)[1][:, :, :k])
    return torch.cat(out, 1)


@torch.no_grad()
def embedding_indices(
    points: torch.Tensor, knn: torch.Tensor, start: int, end: int, sigma_d: float, sigma_a: float
) -> tuple[torch.Tensor, torch.Tensor]:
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
    anchors = points[:, start:end]  # (S, c, 3)
    b = points.unsqueeze(1) - anchors.unsqueeze(2)  # (S, c, n, 3)
    rho = torch.linalg.norm(b, dim=-1) / sigma_d
    near = torch.gather(points, 1, knn[:, start:end].reshape(points.shape[0], -1, 1).expand(-1, -1, 3))
    a = near.view(*knn[:, start:end].shape, 3) - anchors.unsqueeze(2)  # (S, c, k, 3)
    a = a.unsqueeze(2)  # (S, c, 1, k, 3)
    bb = b.unsqueeze(3)  # (S, c, n, 1, 3)
    sin = torch.linalg.norm(torch.linalg.cross(a, bb), dim=-1)  # (S, c, n, k)
    cos = (a * bb).sum(-1)
    alpha = torch.atan2(sin, cos) * (180.0 / (math.pi * sigma_a))
    return rho, alpha


class GeometricStructureEmbedding(nn.Module):
    """Args:
    hidden_dim: d_h (256; KITTI 128).
    sigma_d: distance temperature (0.2 m; KITTI 4.8 m).
    sigma_a: angle temperature in degrees (15).
    angle_k: k_a (3).
    reduction_a: ``max`` (GeoTransformer's) or ``mean``.
    table: ``inference`` (interpolated tables when no gradient is needed), ``always`` or ``off``
        (see the module docstring).
    table_tol: bound on each term's interpolation error (embedding units).
    table_max_size: largest grid (rows) of a table; a cloud needing more uses the exact path.
    """

    def __init__(
        self,
        hidden_dim: int,
        sigma_d: float,
        sigma_a: float,
        angle_k: int,
        reduction_a: str = "max",
        table: str = "inference",
        table_tol: float = 1e-5,
        table_max_size: int = 1 << 16,
    ):
        super().__init__()
        if reduction_a not in ("max", "mean"):
            raise ValueError(f"GeometricStructureEmbedding: reduction_a must be 'max' or 'mean', got {reduction_a!r}")
        if table not in TABLE_MODES:
            raise ValueError(f"GeometricStructureEmbedding: table must be one of {TABLE_MODES}, got {table!r}")
        if not (isinstance(table_tol, (int, float)) and math.isfinite(table_tol) and table_tol > 0):
            raise ValueError(f"GeometricStructureEmbedding: table_tol must be a positive number, got {table_tol!r}")
        self.table = table
        self.table_tol = float(table_tol)
        self.table_max_size = int(table_max_size)
        self.hidden_dim = hidden_dim
        self.sigma_d = float(sigma_d)
        self.sigma_a = float(sigma_a)
        self.angle_k = int(angle_k)
        self.reduction_a = reduction_a
        self.proj_d = nn.Linear(hidden_dim, hidden_dim)
        self.proj_a = nn.Linear(hidden_dim, hidden_dim)

    def embed(
        self,
        rho: torch.Tensor,
        alpha: torch.Tensor,
        tables: EmbeddingTables | None = None,
        out: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``rho (..., n)``, ``alpha (..., n, k)`` -> ``(..., n, d_h)`` (see :class:`_EmbeddingProjection`;
        with ``tables``, interpolated: :class:`_TableLookup`, written into ``out (N, d_h)`` when it
        fits: N entries, the compute dtype, the tables' device)."""
        device_type = rho.device.type
        dtype = (
            torch.get_autocast_dtype(device_type)
            if torch.is_autocast_enabled(device_type)
            else self.proj_d.weight.dtype
        )
        if tables is not None:
            out = _TableLookup.apply(
                rho.reshape(-1),
                alpha.reshape(-1, alpha.shape[-1]),
                tables.t_d,
                tables.t_a,
                tables.inv_d,
                tables.inv_a,
                self.reduction_a,
                dtype,
                out,
            )
            return out.view(*rho.shape, -1)
        out = _EmbeddingProjection.apply(
            rho.reshape(-1),
            alpha.reshape(-1, alpha.shape[-1]),
            self.proj_d.weight,
            self.proj_d.bias,
            self.proj_a.weight,
            self.proj_a.bias,
            self.reduction_a,
            dtype,
        )
        return out.view(*rho.shape, -1)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """``points (n, 3)`` -> full embedding ``(n, n, d_h)``."""
        return self.provider(points, cache=True).full()

    def provider(self, points: torch.Tensor, cache: bool, tables=AUTO, out=None) -> GeometricEmbedding:
        """Row access to ``points``' embedding; ``tables``: from :meth:`tables_for` (shared by the
        clouds of a pair), None for the exact path, default: :meth:`tables_for` of this cloud;
        ``out``: an ``(n * n, d_h)`` buffer the cached interpolated embedding may be written into."""
        return GeometricEmbedding(self, points, cache, tables, out)

    def uses_tables(self) -> bool:
        """Whether this call should interpolate (``table`` mode and whether a gradient is needed)."""
        if self.table == "off":
            return False
        if self.table == "always":
            return True
        return not (torch.is_grad_enabled() and any(p.requires_grad for p in self.parameters()))

    def tables_for(self, clouds: Sequence[torch.Tensor]) -> EmbeddingTables | None:
        """Tables covering every distance within ``clouds`` (a list of ``(n, 3)``), or None where the
        exact path is to be used (mode, or a grid above ``table_max_size``)."""
        if not self.uses_tables() or not clouds:
            return None
        if self.table == "inference" and clouds[0].device.type != "cpu":
            # the tables pay where the exact path is arithmetic-bound (the CPU); on a GPU the exact
            # embedding is a few large matrix products and the table lookups add kernel launches
            return None
        with torch.no_grad():
            span = max(float((p.amax(0) - p.amin(0)).norm()) if p.shape[0] else 0.0 for p in clouds)
        return EmbeddingTables.build(self, span / self.sigma_d, clouds[0].device)

    def padded(self, clouds: Sequence[torch.Tensor], tables=AUTO) -> torch.Tensor | None:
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
        return self.embed(rho, alpha, self.tables_for(list(clouds)) if tables is AUTO else tables)


def _frequencies(d: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """``w_i = 10000^(-2i/d)``, ``(d/2,)``."""
    return torch.exp(torch.arange(0, d, 2, device=device, dtype=torch.float32) * (-math.log(10000.0) / d)).to(dtype)


def _sinusoid_codes(u: torch.Tensor, d: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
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


def table_step(weight: torch.Tensor, tol: float) -> float:
    """Grid step ``h`` for which linear interpolation of ``weight @ e(u)`` errs by at most ``tol``
    in every channel: ``h = sqrt(8 tol / max_c sum_i w_i^2 sqrt(W[c,2i]^2 + W[c,2i+1]^2))``
    (module docstring)."""
    with torch.no_grad():
        w = weight.detach().double()
        freq = _frequencies(w.shape[1], w.device, torch.float64)
        m2 = float((freq.square() * torch.hypot(w[:, 0::2], w[:, 1::2])).sum(1).max())
    return math.sqrt(8.0 * tol / m2) if m2 > 0 else math.inf


class EmbeddingTables:
    """``f_D`` and ``f_A`` (module docstring) on uniform grids: ``t_d (G_d, d)`` over
    ``[0, rho_max]`` and ``t_a (G_a, d)`` over ``[0, 180 / sigma_a]``; ``inv_d`` / ``inv_a`` are the
    inverse steps (grid index = u * inv). The rows are autograd outputs of the projection weights
    (float32, float64 for float64 weights), so the table path trains too."""

    def __init__(self, t_d: torch.Tensor, t_a: torch.Tensor, inv_d: float, inv_a: float):
        self.t_d, self.t_a, self.inv_d, self.inv_a = t_d, t_a, inv_d, inv_a

    @staticmethod
    def build(module: GeometricStructureEmbedding, rho_max: float, device: torch.device) -> EmbeddingTables | None:
        """None when a grid would need more than ``module.table_max_size`` rows."""
        dtype = torch.float64 if module.proj_d.weight.dtype == torch.float64 else torch.float32
        parts = []
        for proj, u_max in ((module.proj_d, rho_max), (module.proj_a, 180.0 / module.sigma_a)):
            h = table_step(proj.weight, module.table_tol)
            size = max(2, int(math.ceil(u_max / h)) + 1) if math.isfinite(h) else 2
            if size > module.table_max_size:
                return None
            u_max = max(u_max, 1e-6)
            grid = torch.arange(size, device=device, dtype=torch.float64) * (u_max / (size - 1))
            # the codes in float64 (large phases), the projection in the table dtype (not autocast's)
            with torch.autocast(device_type=device.type, enabled=False):
                table = _sinusoid_linear(grid, proj.weight.to(dtype), proj.bias.to(dtype), dtype)
            parts.append((table, (size - 1) / u_max))
        (t_d, inv_d), (t_a, inv_a) = parts
        return EmbeddingTables(t_d, t_a, inv_d, inv_a)

    @property
    def sizes(self) -> tuple[int, int]:
        return self.t_d.shape[0], self.t_a.shape[0]


def _bins(u: torch.Tensor, inv: float, size: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Interpolation rows and weights of ``u (c,)`` on a grid of ``size`` rows: ``(c, 2) int64``
    (left, right) and ``(c, 2)`` (1 - f, f) in ``dtype``."""
    x = (u.to(dtype) * inv).clamp_(0.0, size - 1)
    left = x.floor().long().clamp_(max=size - 2)
    f = x - left
    return torch.stack([left, left + 1], 1), torch.stack([1.0 - f, f], 1)


@functools.cache
def _lookup_op():
    """``(float32, float64)`` C++ table lookups (``oaaformer._ext.embedding_table_lookup``), or None."""
    try:
        from oaaformer.ops._ext_loader import ext

        e = ext()
    except ImportError:  # pragma: no cover - only on a broken install
        return None
    if not hasattr(e, "embedding_table_lookup"):
        return None
    return e.embedding_table_lookup, e.embedding_table_lookup_f64


def _interp(table: torch.Tensor, u: torch.Tensor, inv: float) -> torch.Tensor:
    """``(c, d)`` linear interpolation of ``table`` at ``u (c,)``: one two-row embedding bag."""
    idx, wt = _bins(u, inv, table.shape[0], table.dtype)
    return F.embedding_bag(idx, table, per_sample_weights=wt, mode="sum")


def _interp_grad(grad: torch.Tensor, u: torch.Tensor, inv: float, out: torch.Tensor) -> None:
    """``out (G, d) +=`` the table gradient of :func:`_interp` for the output gradient ``grad (c, d)``."""
    idx, wt = _bins(u, inv, out.shape[0], out.dtype)
    g = grad.to(out.dtype)
    out.index_add_(0, idx[:, 0], g * wt[:, :1])
    out.index_add_(0, idx[:, 1], g * wt[:, 1:])


class _TableLookup(torch.autograd.Function):
    """``r = f_D(rho) + red_m f_A(alpha_m)`` with ``f`` interpolated in the tables (module docstring):
    ``rho (N,)``, ``alpha (N, k)``, ``t_d (G_d, d)``, ``t_a (G_a, d)`` -> ``(N, d)`` in ``dtype``.

    Runs in chunks of :data:`TABLE_CHUNK` entries (the temporaries stay in cache; the output is
    written once). Like :class:`_EmbeddingProjection` it keeps only the geometry and, for max, the
    winning neighbour per channel (ties to the first), and returns the gradients of the two tables.
    """

    @staticmethod
    def forward(ctx, rho, alpha, t_d, t_a, inv_d: float, inv_a: float, reduction: str, dtype: torch.dtype, out=None):
        n, k = alpha.shape
        shape = (n, t_d.shape[1])
        if out is not None and (out.shape != shape or out.dtype != dtype or out.device != t_d.device):
            out = None  # not a buffer for this call: allocate
        track = k > 0 and reduction == "max" and ctx.needs_input_grad[3]
        winner = torch.zeros(shape, dtype=torch.uint8, device=t_d.device) if track else None
        ops = _lookup_op()
        if (
            ops is not None
            and not any(ctx.needs_input_grad[2:4])
            and t_d.device.type == "cpu"
            and dtype == t_d.dtype == t_a.dtype
            and dtype in (torch.float32, torch.float64)
        ):
            # CPU inference: one C++ pass, the output written once (same formula; tested)
            def arr(t):
                return t.detach().to(dtype).contiguous().numpy()

            op = ops[0 if dtype == torch.float32 else 1]
            result = op(
                arr(rho),
                arr(alpha),
                arr(t_d),
                arr(t_a),
                inv_d,
                inv_a,
                0 if reduction == "max" else 1,
                torch.get_num_threads(),
                out=None if out is None else out.numpy(),
            )
            out = torch.from_numpy(result) if out is None else out
        else:
            if out is None:
                out = torch.empty(shape, dtype=dtype, device=t_d.device)
            with torch.autocast(device_type=t_d.device.type, enabled=False):
                _TableLookup._run(out, winner, rho, alpha, t_d, t_a, inv_d, inv_a, reduction)
        ctx.save_for_backward(rho, alpha, winner)
        ctx.reduction, ctx.inv = reduction, (inv_d, inv_a)
        ctx.shapes = (t_d.shape, t_a.shape, t_d.dtype)
        return out

    @staticmethod
    def _run(out, winner, rho, alpha, t_d, t_a, inv_d, inv_a, reduction):
        n, k = alpha.shape
        for s in range(0, n, TABLE_CHUNK):
            e = min(s + TABLE_CHUNK, n)
            r = _interp(t_d, rho[s:e], inv_d)
            if k:
                red = _interp(t_a, alpha[s:e, 0], inv_a)
                for m in range(1, k):
                    v = _interp(t_a, alpha[s:e, m], inv_a)
                    if reduction == "max":
                        if winner is not None:
                            winner[s:e].masked_fill_(v > red, m)
                        torch.maximum(red, v, out=red)
                    else:
                        red.add_(v)
                if reduction != "max":
                    red.div_(k)
                torch.add(r, red, out=out[s:e])  # straight into the output (no extra copy)
            else:
                out[s:e] = r

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        rho, alpha, winner = ctx.saved_tensors
        (shape_d, shape_a, tdtype), (inv_d, inv_a) = ctx.shapes, ctx.inv
        n, k = alpha.shape
        g_d = grad.new_zeros(shape_d, dtype=tdtype) if ctx.needs_input_grad[2] else None
        g_a = grad.new_zeros(shape_a, dtype=tdtype) if ctx.needs_input_grad[3] and k else None
        for s in range(0, n, TABLE_CHUNK):
            e = min(s + TABLE_CHUNK, n)
            g = grad[s:e]
            if g_d is not None:
                _interp_grad(g, rho[s:e], inv_d, g_d)
            if g_a is not None:
                for m in range(k):
                    g_m = g.masked_fill(winner[s:e] != m, 0) if ctx.reduction == "max" else g / k
                    _interp_grad(g_m, alpha[s:e, m], inv_a, g_a)
        if g_a is None and ctx.needs_input_grad[3]:
            g_a = grad.new_zeros(shape_a, dtype=tdtype)
        return None, None, g_d, g_a, None, None, None, None, None


class GeometricEmbedding:
    """Row access to one cloud's embedding: cached in full, or recomputed per block of rows.

    Args:
        module: the :class:`GeometricStructureEmbedding` (its weights).
        points: ``(n, 3)``.
        cache: compute ``(n, n, d_h)`` once (training; small n) instead of per block.
        tables: :class:`EmbeddingTables` (interpolated path), None (exact) or ``AUTO``
            (:meth:`GeometricStructureEmbedding.tables_for` of this cloud).
        out: buffer for the cached interpolated embedding (see :meth:`GeometricStructureEmbedding.embed`).
    """

    def __init__(self, module: GeometricStructureEmbedding, points: torch.Tensor, cache: bool, tables=None, out=None):
        self.module = module
        self.points = points.detach()
        self.n = points.shape[0]
        self.tables = module.tables_for([self.points]) if tables is AUTO else tables
        self.knn = angle_knn(self.points, module.angle_k)
        self._full: torch.Tensor | None = None
        if cache:
            self._full = self.rows(0, self.n, use_cache=False, out=out)

    @property
    def cached(self) -> bool:
        return self._full is not None

    def rows_per_block(self, budget_elements: int) -> int:
        """Rows per block so that a block's temporaries stay near ``budget_elements`` floats."""
        per_row = max(1, self.n * self.module.hidden_dim * 3)
        return max(1, budget_elements // per_row)

    def rows(self, start: int, end: int, use_cache: bool = True, out=None) -> torch.Tensor:
        """Embedding rows ``start:end`` -> ``(end-start, n, d_h)``."""
        if use_cache and self._full is not None:
            return self._full[start:end]
        m = self.module
        rho, alpha = embedding_indices(self.points, self.knn, start, end, m.sigma_d, m.sigma_a)
        return m.embed(rho, alpha, self.tables, out)

    def full(self) -> torch.Tensor:
        return self._full if self._full is not None else self.rows(0, self.n)

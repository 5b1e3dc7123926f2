"""Learnable log-domain optimal transport with a dustbin (SuperGlue / GeoTr; the hard matching of
paper Sec. 3.3).

For each patch pair (batch entry) with ``n_r`` valid rows and ``n_c`` valid columns:

1. append a dustbin row and column filled with the learnable scalar ``alpha`` (init 1.0);
2. every entry of an invalid row or column (including its dustbin entry) is set to ``-1e12``;
3. marginals ``log mu_i = -log(n_r + n_c)`` (valid rows), ``log mu_dust = log n_c - log(n_r + n_c)``,
   ``-1e12`` for invalid rows; ``nu`` symmetric with ``log nu_dust = log n_r - log(n_r + n_c)``;
4. ``num_iterations`` (100) times: ``u = log mu - LSE_j(Z + v)``, then ``v = log nu - LSE_i(Z + u)``;
5. output ``Z + u + v + log(n_r + n_c)``: a log-assignment whose exp has valid rows/columns summing
   to 1, the dustbin row summing to ``n_c`` and the dustbin column to ``n_r``.

Computed in float32 (float64 for float64 scores) with autocast disabled: 100 log-sum-exp rounds
in bf16 would not converge. Degenerate pairs (no valid row and/or column) stay finite.

The iterations run as one autograd node (:class:`_SinkhornIterations`) instead of 200
log-sum-exp nodes: it keeps only the per-round log-sum-exps and potentials (``(T, M, K+1)`` and
``(T, M, L+1)`` each) and recomputes each round's softmax in the backward pass. Unrolled autograd would keep two full
``(M, K+1, L+1)`` inputs per round (6.8 GB for a batch of four ModelNet-preset pairs); the
gradient is the same (tested against the unrolled graph in float64). On the CPU the rounds work
in place in one buffer, which also saves the allocation of a full matrix per operation. GPU
inference replays the rounds as one CUDA graph per bucket of patch-pair counts
(:mod:`oaaformer.modules.cuda_graphs`): one launch instead of 600.

Usage::

    ot = LearnableLogOptimalTransport(num_iterations=100)
    log_assign = ot(scores, ref_masks, src_masks)    # (M, K, K) -> (M, K+1, K+1)
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..cuda_graphs import GraphCache
from ..device_strategy import fewest_ops

__all__ = ["LearnableLogOptimalTransport"]


class LearnableLogOptimalTransport(nn.Module):
    """Sinkhorn with a learnable dustbin score ``alpha`` (a 0-d parameter, init 1.0).

    Args:
        num_iterations: Sinkhorn rounds (100; the tiny preset uses fewer).
        inf: the magnitude used for masked log-values (1e12).
    """

    def __init__(self, num_iterations: int = 100, inf: float = 1e12):
        super().__init__()
        if not isinstance(num_iterations, int) or num_iterations < 1:
            raise ValueError(
                f"LearnableLogOptimalTransport: num_iterations must be a positive int, got {num_iterations!r}"
            )
        self.num_iterations = num_iterations
        self.inf = float(inf)
        self.alpha = nn.Parameter(torch.tensor(1.0))

    def forward(self, scores: Tensor, row_masks: Tensor | None = None, col_masks: Tensor | None = None) -> Tensor:
        """Args:
            scores: ``(M, K, L)`` float similarity scores (``F^Q F^P^T / sqrt(d)``).
            row_masks: ``(M, K)`` bool, valid ref patch points (None: all valid).
            col_masks: ``(M, L)`` bool, valid src patch points (None: all valid).

        Returns:
            ``(M, K+1, L+1)`` log-assignment (float32, or float64 for float64 scores); the last row
            and column are the dustbins. Invalid rows/columns hold about ``-1e12``.
        """
        if scores.dim() != 3:
            raise ValueError(
                f"LearnableLogOptimalTransport.forward: scores must be (M, K, L), got {tuple(scores.shape)}"
            )
        M, K, L = scores.shape
        if row_masks is None:
            row_masks = torch.ones(M, K, dtype=torch.bool, device=scores.device)
        if col_masks is None:
            col_masks = torch.ones(M, L, dtype=torch.bool, device=scores.device)
        if row_masks.shape != (M, K) or row_masks.dtype != torch.bool:
            raise ValueError(
                f"LearnableLogOptimalTransport.forward: row_masks must be ({M}, {K}) bool, "
                f"got {tuple(row_masks.shape)} {row_masks.dtype}"
            )
        if col_masks.shape != (M, L) or col_masks.dtype != torch.bool:
            raise ValueError(
                f"LearnableLogOptimalTransport.forward: col_masks must be ({M}, {L}) bool, "
                f"got {tuple(col_masks.shape)} {col_masks.dtype}"
            )
        with torch.autocast(device_type=scores.device.type, enabled=False):
            dtype = torch.float64 if scores.dtype == torch.float64 else torch.float32
            return self._transport(scores.to(dtype), row_masks, col_masks)

    def _transport(self, scores: Tensor, row_masks: Tensor, col_masks: Tensor) -> Tensor:
        M, K, L = scores.shape
        inf = self.inf
        alpha = self.alpha.to(scores.dtype)
        # Padded masks: True = invalid; dustbins are valid.
        bad_rows = torch.cat([~row_masks, row_masks.new_zeros(M, 1)], dim=1)  # (M, K+1)
        bad_cols = torch.cat([~col_masks, col_masks.new_zeros(M, 1)], dim=1)  # (M, L+1)
        z = torch.cat(
            [torch.cat([scores, alpha.expand(M, K, 1)], dim=2), alpha.expand(M, 1, L + 1)], dim=1
        )  # (M, K+1, L+1)
        z = z.masked_fill(bad_rows.unsqueeze(2) | bad_cols.unsqueeze(1), -inf)

        n_r = row_masks.sum(dim=1).to(scores.dtype)  # (M,)
        n_c = col_masks.sum(dim=1).to(scores.dtype)
        total = n_r + n_c
        norm = -torch.log(total.clamp(min=1.0))  # finite for empty pairs
        neg_inf = torch.full_like(norm, -inf)
        log_mu = torch.cat(
            [
                norm.unsqueeze(1).expand(M, K),
                torch.where(n_c > 0, torch.log(n_c.clamp(min=1.0)) + norm, neg_inf)[:, None],
            ],
            1,
        )
        log_nu = torch.cat(
            [
                norm.unsqueeze(1).expand(M, L),
                torch.where(n_r > 0, torch.log(n_r.clamp(min=1.0)) + norm, neg_inf)[:, None],
            ],
            1,
        )
        log_mu = log_mu.masked_fill(bad_rows, -inf)
        log_nu = log_nu.masked_fill(bad_cols, -inf)

        # in place on the CPU; one fused op per log-sum-exp elsewhere (fewer dispatches for a
        # host-bound GPU step, and the caching allocator makes its temporaries cheap)
        in_place = not fewest_ops(z.device)
        if not in_place and GraphCache.applies(z, log_mu, log_nu):  # GPU inference: one replay
            return _graphed_rounds(self.num_iterations)(z, log_mu, log_nu) - norm.view(M, 1, 1)
        # CPU: the factored rounds (exp once, two batched mat-vecs per round) where they are exact
        # to rounding (see _scaled_rounds); every pair needs a valid row and column
        scaled = in_place and bool((n_r > 0).all()) and bool((n_c > 0).all())
        return _SinkhornIterations.apply(
            z, log_mu, log_nu, self.num_iterations, in_place, bad_cols, scaled
        ) - norm.view(M, 1, 1)

    def extra_repr(self) -> str:
        return f"num_iterations={self.num_iterations}"


def _inference_rounds(z: Tensor, log_mu: Tensor, log_nu: Tensor, num_iterations: int) -> Tensor:
    """The log-domain rounds of :class:`_SinkhornIterations` without autograd bookkeeping:
    ``z (M, R, C)``, ``log_mu (M, R)``, ``log_nu (M, C)`` -> ``Z + u_T + v_T`` ``(M, R, C)``.
    Every batch entry is independent of the others and no step waits for the host, so the
    rounds can be recorded as one CUDA graph."""
    buf = torch.empty_like(z)
    u = torch.empty_like(log_mu)
    v = torch.zeros_like(log_nu)
    u_col, v_row = u.unsqueeze(2), v.unsqueeze(1)
    for _ in range(num_iterations):
        torch.add(z, v_row, out=buf)
        torch.sub(log_mu, torch.logsumexp(buf, dim=2), out=u)
        torch.add(z, u_col, out=buf)
        torch.sub(log_nu, torch.logsumexp(buf, dim=1), out=v)
    return torch.add(z, u_col, out=buf).add_(v_row)


# one graph cache per round count; the graphs hold no parameter (alpha is part of z)
_GRAPHED_ROUNDS: dict[int, GraphCache] = {}


def _graphed_rounds(num_iterations: int) -> GraphCache:
    cache = _GRAPHED_ROUNDS.get(num_iterations)
    if cache is None:
        cache = _GRAPHED_ROUNDS[num_iterations] = GraphCache(
            lambda z, mu, nu: _inference_rounds(z, mu, nu, num_iterations)
        )
    return cache


def _logsumexp_into(buf: Tensor, dim: int, out: Tensor, in_place: bool) -> Tensor:
    """``out = LSE(buf, dim)``; ``in_place`` overwrites ``buf`` instead of allocating a temporary."""
    if not in_place:
        return torch.logsumexp(buf, dim=dim, out=out)
    top = buf.amax(dim=dim, keepdim=True)  # finite: masked entries hold -1e12, not -inf
    buf.sub_(top).exp_()
    torch.sum(buf, dim=dim, out=out)
    return out.log_().add_(top.squeeze(dim))


class _SinkhornIterations(torch.autograd.Function):
    """``T`` log-domain Sinkhorn rounds as one node (see the module docstring).

    Forward, with ``v_0 = 0`` and for ``t = 1..T``::

        r_t = LSE_j(Z + v_{t-1}),  u_t = log mu - r_t,   c_t = LSE_i(Z + u_t),  v_t = log nu - c_t

    returns ``Z + u_T + v_T``. Backward: with ``P_t = exp(Z + v_{t-1} - r_t)`` and
    ``Q_t = exp(Z + u_t - c_t)`` (the rounds' row and column softmaxes, recomputed from the stored
    ``u, v, r, c``: bit-identical to the forward's), going from ``t = T`` down::

        dZ -= gv * Q_t,  gu += -sum_j gv_j Q_t,  dZ -= gu * P_t,  gv_{t-1} = -sum_i gu_i P_t

    Inputs: ``z (M, R, C)``, ``log_mu (M, R)``, ``log_nu (M, C)`` (constants), ``T``, and whether
    the log-sum-exps work in place (see :func:`_logsumexp_into`).
    Output: ``(M, R, C)``, same dtype.
    """

    @staticmethod
    def forward(
        ctx,
        z: Tensor,
        log_mu: Tensor,
        log_nu: Tensor,
        num_iterations: int,
        in_place: bool,
        bad_cols: Tensor | None = None,
        scaled: bool = False,
    ) -> Tensor:
        M, R, C = z.shape
        kept = num_iterations if ctx.needs_input_grad[0] else 1
        rows, us = z.new_empty(kept, M, R), z.new_empty(kept, M, R)  # r_t, u_t
        cols, vs = z.new_empty(kept, M, C), z.new_empty(kept + 1, M, C)  # c_t, v_t (vs[0] = v_0 = 0)
        vs[0].zero_()
        # per-round views made once (each view op costs a dispatch on a host-bound GPU step)
        row_t, col_t = rows.unbind(0), cols.unbind(0)
        u_t, u_col = us.unbind(0), us.unsqueeze(3).unbind(0)
        v_t, v_row = vs.unbind(0), vs.unsqueeze(2).unbind(0)
        if scaled and _scaled_rounds(z, log_mu, log_nu, num_iterations, kept, bad_cols, row_t, col_t, u_t, v_t):
            if kept == num_iterations:
                ctx.save_for_backward(z, rows, cols, us, vs)
            return torch.add(z, u_col[-1]).add_(v_row[-1])
        vs[0].zero_()
        buf = torch.empty_like(z)
        for t in range(num_iterations):
            i = min(t, kept - 1)  # without a backward, one slot is overwritten every round
            torch.add(z, v_row[min(t, kept)], out=buf)
            torch.sub(log_mu, _logsumexp_into(buf, 2, row_t[i], in_place), out=u_t[i])
            torch.add(z, u_col[i], out=buf)
            torch.sub(log_nu, _logsumexp_into(buf, 1, col_t[i], in_place), out=v_t[i + 1])
        if kept == num_iterations:
            ctx.save_for_backward(z, rows, cols, us, vs)
        return torch.add(z, u_col[-1], out=buf).add_(v_row[-1])

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: Tensor):
        z, rows, cols, us, vs = ctx.saved_tensors
        grad_z = grad.clone()
        grad_u = grad.sum(dim=2)  # of u_T and v_T, through the output
        grad_v = grad.sum(dim=1)
        buf = torch.empty_like(z)
        r_col, c_row = rows.unsqueeze(3).unbind(0), cols.unsqueeze(2).unbind(0)
        u_col, v_row = us.unsqueeze(3).unbind(0), vs.unsqueeze(2).unbind(0)
        for t in range(rows.shape[0] - 1, -1, -1):
            # v_t = log nu - LSE_i(Z + u_t)
            torch.add(z, u_col[t], out=buf)
            buf.sub_(c_row[t]).exp_().mul_(grad_v.unsqueeze(1))
            grad_z.sub_(buf)
            grad_u = grad_u.sub_(buf.sum(dim=2)) if grad_u is not None else buf.sum(dim=2).neg_()
            # u_t = log mu - LSE_j(Z + v_{t-1})
            torch.add(z, v_row[t], out=buf)
            buf.sub_(r_col[t]).exp_().mul_(grad_u.unsqueeze(2))
            grad_z.sub_(buf)
            grad_v = buf.sum(dim=1).neg_()
            grad_u = None  # u_{t-1} reaches the loss only through round t-1's column update
        return grad_z, None, None, None, None, None, None


# smallest log of a factored row/column sum that keeps full precision (float32: 2^-126 ~ e^-87)
_SCALED_FLOOR = {torch.float32: -60.0, torch.float64: -600.0}


def _scaled_rounds(z, log_mu, log_nu, num_iterations, kept, bad_cols, row_t, col_t, u_t, v_t) -> bool:
    """The rounds of :class:`_SinkhornIterations` with every log-sum-exp factored (CPU): with the
    row maxima ``m_i = max_j Z_ij`` and ``E = exp(Z - m)`` (computed once, entries in [0, 1]),

        LSE_j(Z_ij + v_j) = m_i + a + log sum_j E_ij exp(v_j - a)          (a = max over valid j of v_j)
        LSE_i(Z_ij + u_i) = b + log sum_i E_ij exp(m_i + u_i - b)          (b = max_i (m_i + u_i))

    i.e. two batched mat-vecs per round instead of two exponentials of the whole ``(M, R, C)``
    matrix: the same numbers up to rounding (tested against the log-domain rounds in float64).
    A masked column (all ``-inf`` = -1e12) is given the log-domain value ``-inf + LSE_i u_i`` (its
    factored sum is 0). Writes ``r_t, c_t, u_t, v_t`` like the log-domain loop (``v_t[0]``
    is zero). Returns False, having written nothing that the caller keeps, when a factored sum
    falls below :data:`_SCALED_FLOOR` (scores spread over ~60 nats or more): the caller then
    runs the log-domain rounds."""
    floor = _SCALED_FLOOR.get(z.dtype)
    if floor is None or bad_cols is None:
        return False
    top = z.amax(dim=2, keepdim=True)  # (M, R, 1)
    e = (z - top).exp_()  # (M, R, C)
    # both sums as a row vector times a matrix (bmm of (M, 1, .) by (M, ., .): several times
    # faster on the CPU than a matrix times a column vector), so E is kept in both layouts
    e_t = e.transpose(1, 2).contiguous()  # (M, C, R)
    top = top.squeeze(2)  # (M, R)
    valid_cols = ~bad_cols
    lowest = z.new_full((), float("inf"))
    v = v_t[0]
    for t in range(num_iterations):
        i = min(t, kept - 1)
        a = v.masked_fill(bad_cols, float("-inf")).amax(dim=1, keepdim=True)  # (M, 1)
        s_row = torch.bmm((v - a).exp_().unsqueeze(1), e_t).squeeze(1)  # (M, R)
        lowest = torch.minimum(lowest, s_row.amin())
        r = row_t[i]
        torch.add(s_row.log_(), top, out=r).add_(a)
        u = torch.sub(log_mu, r, out=u_t[i])
        w = top + u  # (M, R)
        b = w.amax(dim=1, keepdim=True)
        ew = (w - b).exp_()
        s_col = torch.bmm(ew.unsqueeze(1), e).squeeze(1)  # (M, C)
        lowest = torch.minimum(lowest, s_col.masked_fill(~valid_cols, 1.0).amin())
        c = col_t[i]
        # masked columns: -inf + LSE_i(u_i), as the log-domain LSE_i(Z_ij + u_i) with Z_ij = -inf
        # gives (-inf: the masked value, which log nu also holds there)
        lse_u = torch.logsumexp(u, dim=1, keepdim=True)
        torch.where(bad_cols, log_nu + lse_u, s_col.log_() + b, out=c)
        v = torch.sub(log_nu, c, out=v_t[i + 1])
    return bool(lowest.log() >= floor)

"""Linear attention with the ``elu + 1`` kernel (paper Eq. 7) and optional 3D RoPE.

For queries ``q_i`` and keys/values ``(k_j, v_j)`` of one head, with ``phi(u) = elu(u) + 1``:

    out_i = phi(q_i)^T (sum_j phi(k_j) v_j^T) / (phi(q_i)^T sum_j phi(k_j) + eps)

which equals explicit attention with weights ``phi(q_i).phi(k_j) / (sum_j phi(q_i).phi(k_j) + eps)``
but costs ``O((L + S) d_h^2)`` instead of ``O(L S d_h)``. ``v`` is divided by the key count ``S``
before the sum and the result multiplied back (LoFTR's overflow guard); this leaves the value
unchanged.

With RoPE (the RoFormer linear form, docs/design.md, Design decisions) the rotation acts on
``phi(q)`` and ``phi(k)`` in the numerator only, the denominator stays un-rotated (and therefore
positive):

    out_i = (R_i phi(q_i))^T sum_j (R_j phi(k_j)) v_j^T / (phi(q_i)^T sum_j phi(k_j) + eps)

Low-precision inputs (fp16/bf16, or autocast) are computed in float32 and cast back.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .rope import apply_rope

__all__ = ["elu_feature_map", "linear_attention", "kernel_scores", "MultiHeadLinearAttention"]

RopeCode = tuple[Tensor, Tensor]  # (cos, sin), each (N, P) from rope_cos_sin


def elu_feature_map(x: Tensor) -> Tensor:
    """``phi(x) = elu(x) + 1`` (elementwise, > 0), same shape and dtype as ``x``."""
    return F.elu(x) + 1.0


def linear_attention(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    q_rope: RopeCode | None = None,
    k_rope: RopeCode | None = None,
    eps: float = 1e-6,
    key_mask: Tensor | None = None,
) -> Tensor:
    """Multi-head linear attention on pre-projected heads (``phi`` applied inside).

    Args:
        q: ``(..., L, H, D)`` queries (before the feature map).
        k: ``(..., S, H, D)`` keys (before the feature map).
        v: ``(..., S, H, Dv)`` values.
        q_rope, k_rope: ``(cos, sin)`` of shape ``(..., L, P)`` / ``(..., S, P)`` from
            :func:`~oaaformer.modules.fine.rope.rope_cos_sin`, or both ``None`` (no RoPE).
        eps: added to the denominator (1e-6).
        key_mask: ``(..., S)`` bool, True for real keys (zero-padded batches of sequences); each
            sequence then gives what it gives alone, zeros when it has no real key.

    Returns:
        ``(..., L, H, Dv)`` of ``q.dtype``. With ``S == 0`` the result is zeros.
    """
    if q.dim() < 3 or k.dim() != q.dim() or v.dim() != q.dim():
        raise ValueError(
            f"linear_attention: q, k, v must be (..., N, H, D) with equal rank, got "
            f"{tuple(q.shape)}, {tuple(k.shape)}, {tuple(v.shape)}"
        )
    if k.shape[-3:-1] != v.shape[-3:-1] or q.shape[-2] != k.shape[-2] or q.shape[-1] != k.shape[-1]:
        raise ValueError(
            f"linear_attention: shapes do not agree: q {tuple(q.shape)}, k {tuple(k.shape)}, v {tuple(v.shape)}"
        )
    if (q_rope is None) != (k_rope is None):
        raise ValueError("linear_attention: q_rope and k_rope must both be given or both be None")
    out_dtype = q.dtype
    S = k.shape[-3]
    if S == 0:
        return q.new_zeros(*q.shape[:-1], v.shape[-1])
    with torch.autocast(device_type=q.device.type, enabled=False):
        work = torch.float64 if q.dtype == torch.float64 else torch.float32
        q, k, v = q.to(work), k.to(work), v.to(work)
        phi_q, phi_k = elu_feature_map(q), elu_feature_map(k)
        count = S
        if key_mask is not None:
            if key_mask.shape != k.shape[:-2]:
                raise ValueError(
                    f"linear_attention: key_mask must be {tuple(k.shape[:-2])}, got {tuple(key_mask.shape)}"
                )
            phi_k = phi_k * key_mask[..., None, None].to(work)  # padding adds nothing to any sum
            count = key_mask.sum(-1).clamp(min=1).to(work)[..., None, None, None]
        denom = torch.einsum("...lhd,...hd->...lh", phi_q, phi_k.sum(dim=-3)) + eps
        if q_rope is not None:
            phi_q = apply_rope(phi_q, *q_rope)
            phi_k = apply_rope(phi_k, *k_rope)
        v = v / count  # overflow guard; multiplied back below
        kv = torch.einsum("...shd,...shv->...hdv", phi_k, v)
        num = torch.einsum("...lhd,...hdv->...lhv", phi_q, kv)
        out = num / denom.unsqueeze(-1) * count
    return out.to(out_dtype)


class MultiHeadLinearAttention(nn.Module):
    """Projections + :func:`linear_attention` + merge, all bias-free (no LN).

    ``q = W_q (x + x_pe)``, ``k = W_k (m + m_pe)``, ``v = W_v m``, split into ``num_heads`` heads
    of ``d_model // num_heads``; the result is ``W_merge concat_heads(out)``. ``x_pe``/``m_pe``
    carry the absolute position code (ablation), ``x_rope``/``m_rope`` the RoPE angles.

    Args:
        d_model: feature width ``d`` (divisible by ``num_heads``).
        num_heads: ``h``.
        eps: denominator epsilon.
    """

    def __init__(self, d_model: int = 256, num_heads: int = 4, eps: float = 1e-6):
        super().__init__()
        if num_heads < 1 or d_model % num_heads != 0:
            raise ValueError(
                f"MultiHeadLinearAttention: d_model must be divisible by num_heads, got "
                f"d_model={d_model}, num_heads={num_heads}"
            )
        self.d_model, self.num_heads, self.eps = d_model, num_heads, eps
        self.head_dim = d_model // num_heads
        self.q_proj = nn.Linear(d_model, d_model, bias=False)
        self.k_proj = nn.Linear(d_model, d_model, bias=False)
        self.v_proj = nn.Linear(d_model, d_model, bias=False)
        self.merge = nn.Linear(d_model, d_model, bias=False)

    def forward(
        self,
        x: Tensor,
        m: Tensor,
        x_rope: RopeCode | None = None,
        m_rope: RopeCode | None = None,
        x_pe: Tensor | None = None,
        m_pe: Tensor | None = None,
    ) -> Tensor:
        """Args: ``x (L, d)`` queries, ``m (S, d)`` keys/values (``m is x`` for self-attention),
        ``x_rope``/``m_rope`` ``(cos, sin)`` each ``(L, P)``/``(S, P)`` or None,
        ``x_pe (L, d)``/``m_pe (S, d)`` or None. Returns the message ``(L, d)``."""
        if x.dim() != 2 or m.dim() != 2 or x.shape[1] != self.d_model or m.shape[1] != self.d_model:
            raise ValueError(
                f"MultiHeadLinearAttention.forward: x and m must be (N, {self.d_model}), "
                f"got {tuple(x.shape)} and {tuple(m.shape)}"
            )
        h, dh = self.num_heads, self.head_dim
        q = self.q_proj(x if x_pe is None else x + x_pe).view(x.shape[0], h, dh)
        k = self.k_proj(m if m_pe is None else m + m_pe).view(m.shape[0], h, dh)
        v = self.v_proj(m).view(m.shape[0], h, dh)
        out = linear_attention(q, k, v, x_rope, m_rope, eps=self.eps)  # (L, h, dh)
        return self.merge(out.reshape(x.shape[0], self.d_model))

    def forward_padded(
        self,
        x: Tensor,
        m: Tensor,
        key_mask: Tensor,
        x_rope: RopeCode | None = None,
        m_rope: RopeCode | None = None,
        x_pe: Tensor | None = None,
        m_pe: Tensor | None = None,
    ) -> Tensor:
        """Zero-padded batch: ``x (B, L, d)``, ``m (B, S, d)``, ``key_mask (B, S)`` bool, RoPE
        ``(B, L, P)``/``(B, S, P)``, codes ``(B, L, d)``/``(B, S, d)``. Returns ``(B, L, d)``;
        every real row equals :meth:`forward` of its own sequence."""
        h, dh = self.num_heads, self.head_dim
        q = self.q_proj(x if x_pe is None else x + x_pe).unflatten(-1, (h, dh))
        k = self.k_proj(m if m_pe is None else m + m_pe).unflatten(-1, (h, dh))
        v = self.v_proj(m).unflatten(-1, (h, dh))
        out = linear_attention(q, k, v, x_rope, m_rope, eps=self.eps, key_mask=key_mask)  # (B, L, h, dh)
        return self.merge(out.flatten(-2))

    def extra_repr(self) -> str:
        return f"d_model={self.d_model}, num_heads={self.num_heads}, eps={self.eps}"


def kernel_scores(q: Tensor, k: Tensor, q_rope: RopeCode | None = None, k_rope: RopeCode | None = None) -> Tensor:
    """Unnormalised numerator scores ``(R_i phi(q_i)) . (R_j phi(k_j))`` as ``(H, L, S)``.

    O(L S) memory: for tests and diagnostics on small inputs only (``q (L,H,D)``, ``k (S,H,D)``).
    """
    phi_q, phi_k = elu_feature_map(q), elu_feature_map(k)
    if q_rope is not None:
        phi_q, phi_k = apply_rope(phi_q, *q_rope), apply_rope(phi_k, *k_rope)
    return torch.einsum("lhd,shd->hls", phi_q, phi_k)

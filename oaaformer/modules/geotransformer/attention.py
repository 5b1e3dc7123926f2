"""Multi-head attention layers of the coarse level (paper Section 3.2, GeoTransformer layout).

* :class:`MultiHeadAttention` - softmax attention of ``x (n, d)`` over a memory ``m (m, d)``;
  with ``position=True`` it adds the geometric term ``q_i . (W_P r_ij)`` (geometric
  self-attention). The position term is evaluated as ``(W_P^T q_i) . r_ij + q_i . b_P``, which is
  the same number without projecting the ``(n, n, d)`` embedding in every layer, and it runs over
  blocks of query rows so that the embedding may be produced block by block.
* :class:`TransformerLayer` - attention -> Linear -> residual -> LayerNorm, then the FFN
  ``Linear(d, 2d) - ReLU - Linear(2d, d)`` -> residual -> LayerNorm. No dropout.

Bias terms that only add a per-query constant to the logits (``b_k``, ``b_P``) cancel in the
softmax; they are kept so that the parameter set equals GeoTransformer's.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .embedding import GeometricEmbedding


class MultiHeadAttention(nn.Module):
    """Args:
    d_model: d (divisible by num_heads).
    num_heads: h.
    position: add the geometric structure term (self-attention only).
    block_elements: float budget of one block of query rows (scores plus embedding rows).
    """

    def __init__(self, d_model: int, num_heads: int, position: bool = False, block_elements: int = 1 << 25):
        super().__init__()
        if d_model % num_heads != 0:
            raise ValueError(f"MultiHeadAttention: d_model ({d_model}) must be a multiple of num_heads ({num_heads})")
        self.d_model = d_model
        self.num_heads = num_heads
        self.head_dim = d_model // num_heads
        self.proj_q = nn.Linear(d_model, d_model)
        self.proj_k = nn.Linear(d_model, d_model)
        self.proj_v = nn.Linear(d_model, d_model)
        self.proj_p = nn.Linear(d_model, d_model) if position else None
        self.block_elements = int(block_elements)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        return x.reshape(x.shape[0], self.num_heads, self.head_dim).transpose(0, 1)  # (h, n, c)

    def forward(
        self, x: torch.Tensor, memory: torch.Tensor, embedding: GeometricEmbedding | None = None
    ) -> torch.Tensor:
        """Args:
            x: ``(n, d)`` queries.
            memory: ``(m, d)`` keys/values.
            embedding: rows ``r_ij (n, m, d)`` of the geometric structure embedding (``m == n``);
                required iff the layer was built with ``position=True``.

        Returns:
            ``(n, d)`` attention output (heads concatenated, before the output Linear).
        """
        if (embedding is None) != (self.proj_p is None):
            raise ValueError("MultiHeadAttention.forward: embedding must be given exactly when position=True")
        n, m = x.shape[0], memory.shape[0]
        q = self._heads(self.proj_q(x))
        k = self._heads(self.proj_k(memory))
        v = self._heads(self.proj_v(memory))
        scale = self.head_dim**-0.5
        if embedding is None:
            return self._attend(q, k, v, scale, None, None, None).transpose(0, 1).reshape(n, self.d_model)
        # (W_P r)_h = W_P[h] r + b_P[h]  =>  q_h . (W_P r)_h = (W_P[h]^T q_h) . r + q_h . b_P[h]
        w_p = self.proj_p.weight.reshape(self.num_heads, self.head_dim, self.d_model)
        q_p = torch.einsum("hnc,hcd->hnd", q, w_p)  # (h, n, d)
        q_b = torch.einsum("hnc,hc->hn", q, self.proj_p.bias.reshape(self.num_heads, self.head_dim))
        if embedding.cached:
            rows = n
        else:
            rows = embedding.rows_per_block(self.block_elements)
        rows = max(1, min(n, rows, self.block_elements // max(1, self.num_heads * m * 2)))
        outs = [
            self._attend(
                q[:, s : s + rows],
                k,
                v,
                scale,
                q_p[:, s : s + rows],
                q_b[:, s : s + rows],
                embedding.rows(s, min(s + rows, n)),
            )
            for s in range(0, n, rows)
        ]
        out = outs[0] if len(outs) == 1 else torch.cat(outs, 1)
        return out.transpose(0, 1).reshape(n, self.d_model)

    def forward_padded(
        self, x: torch.Tensor, memory: torch.Tensor, key_mask: torch.Tensor, embedding: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Several sequences at once, zero-padded to one length (a batch of pairs in training).

        Args:
            x: ``(S, n, d)`` queries; memory: ``(S, m, d)``.
            key_mask: ``(S, m)`` bool, True for real memory rows (padding gets no attention).
            embedding: ``(S, n, m, d)`` geometric embedding (``position=True`` only).

        Returns:
            ``(S, n, d)``; each real query row equals :meth:`forward` on its unpadded sequence.
        """
        if (embedding is None) != (self.proj_p is None):
            raise ValueError("MultiHeadAttention.forward_padded: embedding must be given exactly when position=True")
        S, n = x.shape[0], x.shape[1]

        def heads(t):
            return t.reshape(S, t.shape[1], self.num_heads, self.head_dim).transpose(1, 2)  # (S, h, l, c)

        q, k, v = heads(self.proj_q(x)), heads(self.proj_k(memory)), heads(self.proj_v(memory))
        scores = torch.matmul(q, k.transpose(2, 3))  # (S, h, n, m)
        if embedding is not None:
            w_p = self.proj_p.weight.reshape(self.num_heads, self.head_dim, self.d_model)
            q_p = torch.einsum("shnc,hcd->shnd", q, w_p)
            q_b = torch.einsum("shnc,hc->shn", q, self.proj_p.bias.reshape(self.num_heads, self.head_dim))
            scores = scores + _position_logits(q_p, embedding) + q_b.unsqueeze(-1)
        scores = (scores * self.head_dim**-0.5).masked_fill(~key_mask[:, None, None, :], float("-inf"))
        out = torch.matmul(F.softmax(scores, dim=-1), v)  # (S, h, n, c)
        return out.transpose(1, 2).reshape(S, n, self.d_model)

    @staticmethod
    def _attend(q, k, v, scale, q_p, q_b, r):
        scores = torch.matmul(q, k.transpose(1, 2))  # (h, c, m)
        if r is not None:
            scores = scores + _position_logits(q_p.unsqueeze(0), r.unsqueeze(0))[0] + q_b.unsqueeze(-1)
        attn = F.softmax(scores * scale, dim=-1)
        return torch.matmul(attn, v)  # (h, c, head_dim)


def _position_logits(q_p: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
    """``(W_P^T q) . r_ij`` for every head: ``q_p (S, h, n, d)``, ``embedding (S, n, m, d)`` ->
    ``(S, h, n, m)``. One bmm with the embedding as the left operand in its own layout, so that
    the backward writes the embedding's ``(S, n, m, d)`` gradient contiguously (an einsum's
    backward produced it as ``(.., d, m)`` and copied the whole tensor once per layer)."""
    S, h, n, d = q_p.shape
    m = embedding.shape[2]
    q_cols = q_p.permute(0, 2, 3, 1).reshape(S * n, d, h)  # small copy
    logits = torch.bmm(embedding.reshape(S * n, m, d), q_cols)  # (S n, m, h)
    return logits.view(S, n, m, h).permute(0, 3, 1, 2)


class TransformerLayer(nn.Module):
    """One attention block: attention + Linear + residual + LayerNorm, then FFN + residual + LayerNorm.

    Args:
        d_model, num_heads: width and heads.
        position: geometric self-attention (needs an embedding in ``forward``).
    """

    def __init__(self, d_model: int, num_heads: int, position: bool = False):
        super().__init__()
        self.attention = MultiHeadAttention(d_model, num_heads, position=position)
        self.linear = nn.Linear(d_model, d_model)
        self.norm = nn.LayerNorm(d_model)
        self.expand = nn.Linear(d_model, 2 * d_model)
        self.squeeze = nn.Linear(2 * d_model, d_model)
        self.norm_out = nn.LayerNorm(d_model)

    def forward(
        self, x: torch.Tensor, memory: torch.Tensor, embedding: GeometricEmbedding | None = None
    ) -> torch.Tensor:
        """``x (n, d)``, ``memory (m, d)`` -> ``(n, d)``."""
        return self._feed_forward(x, self.attention(x, memory, embedding))

    def forward_padded(
        self, x: torch.Tensor, memory: torch.Tensor, key_mask: torch.Tensor, embedding: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``x (S, n, d)``, ``memory (S, m, d)``, ``key_mask (S, m)`` -> ``(S, n, d)``
        (see :meth:`MultiHeadAttention.forward_padded`)."""
        return self._feed_forward(x, self.attention.forward_padded(x, memory, key_mask, embedding))

    def _feed_forward(self, x: torch.Tensor, attended: torch.Tensor) -> torch.Tensor:
        h = self.norm(x + self.linear(attended))
        return self.norm_out(h + self.squeeze(F.relu(self.expand(h))))

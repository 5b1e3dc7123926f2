"""Interleaved geometric transformer of the coarse level (paper Section 3.2)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..device_strategy import fewest_ops
from ..padding import pad_rows, sequence_mask, unpad_rows
from ..scratch import ScratchBuffers
from .attention import TransformerLayer
from .embedding import GeometricStructureEmbedding


class GeometricTransformer(nn.Module):
    """``in_proj -> [self, cross] x N_c -> out_proj`` over the superpoints of one pair.

    Self blocks use geometric self-attention with one weight set shared by both clouds; cross
    blocks are sequential (``Q <- layer(Q, P)``, then ``P <- layer(P, Q_updated)``).

    Args:
        input_dim: C_c (coarse backbone width).
        output_dim: 256.
        hidden_dim: d_h.
        num_heads: h (4).
        blocks: list of ``"self"`` / ``"cross"``.
        sigma_d, sigma_a, angle_k, reduction_a: parameters of the geometric structure embedding.
        cache_elements: the ``(n, n, d_h)`` embedding is cached when it holds at most this many
            floats (or gradients are needed); otherwise it is recomputed block by block.
        embedding_table, embedding_table_tol: interpolated structure embedding (``inference``,
            ``always`` or ``off``) and its error bound (see ``embedding.py``).
        scratch_elements: in inference the interpolated embedding of each cloud is written into a
            buffer kept for the next forward when it holds at most this many floats
            (:class:`~oaaformer.modules.scratch.ScratchBuffers`; 0: a fresh tensor every time).
    """

    def __init__(
        self,
        input_dim: int,
        output_dim: int,
        hidden_dim: int,
        num_heads: int,
        blocks: Sequence[str],
        sigma_d: float,
        sigma_a: float,
        angle_k: int,
        reduction_a: str = "max",
        cache_elements: int = 1 << 28,
        embedding_table: str = "inference",
        embedding_table_tol: float = 1e-5,
        scratch_elements: int = 0,
    ):
        super().__init__()
        for b in blocks:
            if b not in ("self", "cross"):
                raise ValueError(f"GeometricTransformer: blocks must be 'self' or 'cross', got {b!r}")
        self.blocks = list(blocks)
        self.embedding = GeometricStructureEmbedding(
            hidden_dim, sigma_d, sigma_a, angle_k, reduction_a, table=embedding_table, table_tol=embedding_table_tol
        )
        self.in_proj = nn.Linear(input_dim, hidden_dim)
        self.layers = nn.ModuleList(
            [TransformerLayer(hidden_dim, num_heads, position=(b == "self")) for b in self.blocks]
        )
        self.out_proj = nn.Linear(hidden_dim, output_dim)
        self.cache_elements = int(cache_elements)
        self.scratch = ScratchBuffers(int(scratch_elements))

    def forward(
        self, ref_points: torch.Tensor, src_points: torch.Tensor, ref_feats: torch.Tensor, src_feats: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Args:
            ref_points ``(a, 3)``, src_points ``(b, 3)``: superpoints;
            ref_feats ``(a, C_c)``, src_feats ``(b, C_c)``: backbone coarse features.

        Returns:
            ``H^Q (a, output_dim)``, ``H^P (b, output_dim)``.
        """
        d = self.embedding.hidden_dim
        need_grad = torch.is_grad_enabled() and any(p.requires_grad for p in self.embedding.parameters())
        tables = self.embedding.tables_for([ref_points, src_points])  # one pair of tables for both clouds

        def provider(points: torch.Tensor, slot: str):
            n = points.shape[0]
            cache = need_grad or n * n * d <= self.cache_elements
            # the buffers outlive the forward, so only where nothing keeps a reference (no autograd)
            out = None
            if cache and tables is not None and not need_grad and points.device.type == "cpu":
                out = self.scratch.get(slot, (n * n, d), tables.t_d.dtype)
            return self.embedding.provider(points, cache=cache, tables=tables, out=out)

        ref_emb = provider(ref_points, "ref")
        src_emb = provider(src_points, "src")
        ref = self.in_proj(ref_feats)
        src = self.in_proj(src_feats)
        for kind, layer in zip(self.blocks, self.layers):
            if kind == "self":
                ref = layer(ref, ref, ref_emb)
                src = layer(src, src, src_emb)
            else:
                ref = layer(ref, src)
                src = layer(src, ref)
        return self.out_proj(ref), self.out_proj(src)

    def forward_pairs(
        self,
        ref_points: Sequence[torch.Tensor],
        src_points: Sequence[torch.Tensor],
        ref_feats: Sequence[torch.Tensor],
        src_feats: Sequence[torch.Tensor],
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """:meth:`forward` of B pairs (lists of per-pair tensors) -> ``[(H^Q, H^P)] * B``.

        With B > 1 and every cloud's embedding cacheable, all 2B clouds run as one zero-padded
        batch with key masks, so each layer launches its kernels once per batch instead of 4B times
        (GPU training is bound by kernel launches). The results equal the per-pair ones.
        """
        num_pairs = len(ref_points)
        if not (len(src_points) == len(ref_feats) == len(src_feats) == num_pairs):
            raise ValueError("GeometricTransformer.forward_pairs: the four lists must have one entry per pair")
        clouds = list(ref_points) + list(src_points)
        d = self.embedding.hidden_dim
        need_grad = torch.is_grad_enabled() and any(p.requires_grad for p in self.embedding.parameters())
        n_max = max(p.shape[0] for p in clouds)
        # a single pair too on a GPU: its two clouds then share every layer's launches
        several = num_pairs > 1 or (num_pairs == 1 and fewest_ops(clouds[0].device))
        batched = several and (need_grad or len(clouds) * n_max**2 * d <= self.cache_elements)
        if not batched:
            return [self(*args) for args in zip(ref_points, src_points, ref_feats, src_feats)]
        sizes = [p.shape[0] for p in clouds]
        x = self.in_proj(torch.cat(list(ref_feats) + list(src_feats)))  # (sum n, d)
        mask = sequence_mask(sizes, x.device)
        # one padded embedding pass for all clouds where ops are what costs (GPU), else per cloud;
        # stacked, not slice-assigned into one zero tensor (whose backward clones the whole
        # gradient once per cloud)
        tables = self.embedding.tables_for(clouds)
        emb = self.embedding.padded(clouds, tables) if fewest_ops(x.device) else None  # (2B, n_max, n_max, d)
        if emb is None:  # CPU, or a cloud of <= k_a superpoints
            emb = torch.stack(
                [
                    F.pad(
                        self.embedding.provider(pts, cache=True, tables=tables).full(),
                        (0, 0, 0, n_max - n, 0, n_max - n),
                    )
                    for pts, n in zip(clouds, sizes)
                ]
            )
        h = pad_rows(x, sizes)  # (2B, n_max, d)
        for kind, layer in zip(self.blocks, self.layers):
            if kind == "self":
                h = layer.forward_padded(h, h, mask, emb)
            elif num_pairs == 1:  # one sequence per side: the unpadded layer needs no key mask
                ref = layer(h[0, : sizes[0]], h[1, : sizes[1]])
                h = pad_rows(torch.cat([ref, layer(h[1, : sizes[1]], ref)]), sizes)
            else:  # sequential: Q <- layer(Q, P), then P <- layer(P, Q_updated)
                ref = layer.forward_padded(h[:num_pairs], h[num_pairs:], mask[num_pairs:])
                src = layer.forward_padded(h[num_pairs:], ref, mask[:num_pairs])
                h = torch.cat([ref, src])
        out = self.out_proj(unpad_rows(h, sizes)).split(sizes)
        return [(out[b], out[num_pairs + b]) for b in range(num_pairs)]

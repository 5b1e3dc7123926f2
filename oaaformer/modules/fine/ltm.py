"""The fine-level linear transformer (LTM, paper Section 3.3, Eqs. 7-9): interleaved linear self/cross layers.

One layer (LoFTR/Lepard encoder style, bias-free matrices, Xavier-uniform init)::

    msg = LN_1(W_merge . concat_heads(linear_attention(W_q x, W_k m, W_v m)))
    msg = LN_2(MLP([x || msg]))          # MLP = Linear(2d, 2d) - ReLU - Linear(2d, d)
    x   = x + msg

``m = x`` in self layers, the other cloud in cross layers. Each block has its own weights, shared
by both clouds. Cross blocks are sequential, ref first: ``ref <- layer(ref, src)`` then
``src <- layer(src, ref_updated)`` (as the coarse transformer).

Position code (``pe``):

* ``"rope"``: 3D RoPE on ``phi(q)``, ``phi(k)`` in the numerator of every **self** layer
  (and of cross layers too when ``rope_in_cross=True``; docs/design.md, Design decisions).
  Coordinates are taken relative to the pair's minimum corner and divided by ``pe_scale`` (the
  fine voxel size).
* ``"absolute"``: the sinusoidal code (same frequencies as RoPE unless
  ``abs_pe_num_frequencies`` says otherwise, zero-padded to ``d``) added to the inputs of ``W_q``
  and ``W_k`` in every layer (Table 7 ablation).
* ``"none"``: no position information.

Usage::

    ltm = LinearTransformer(d=256, num_heads=4, pe="rope", pe_scale=0.05)
    ref_f, src_f = ltm(ref_feats, src_feats, ref_points, src_points)  # (m,256), (n,256)
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from ..device_strategy import fewest_ops
from ..padding import pad_rows, sequence_mask, unpad_rows
from .linear_attention import MultiHeadLinearAttention, RopeCode
from .rope import absolute_position_embedding, rope_cos_sin, rope_num_pairs

__all__ = ["LinearTransformerLayer", "LinearTransformer", "fine_pe_scale"]

_PE_TYPES = ("rope", "absolute", "none")


class LinearTransformerLayer(nn.Module):
    """One LTM layer (LoFTR encoder layout).

    Args:
        d_model: feature width ``d``.
        num_heads: ``h`` (``d % h == 0``).
        eps: linear-attention denominator epsilon.
    """

    def __init__(self, d_model: int = 256, num_heads: int = 4, eps: float = 1e-6):
        super().__init__()
        self.attention = MultiHeadLinearAttention(d_model, num_heads, eps=eps)
        self.norm1 = nn.LayerNorm(d_model)
        self.mlp = nn.Sequential(
            nn.Linear(2 * d_model, 2 * d_model, bias=False),
            nn.ReLU(inplace=True),
            nn.Linear(2 * d_model, d_model, bias=False),
        )
        self.norm2 = nn.LayerNorm(d_model)

    def forward(
        self,
        x: Tensor,
        m: Tensor,
        x_rope: RopeCode | None = None,
        m_rope: RopeCode | None = None,
        x_pe: Tensor | None = None,
        m_pe: Tensor | None = None,
    ) -> Tensor:
        """``x (L, d)`` queries, ``m (S, d)`` keys/values; optional RoPE ``(cos, sin)`` each
        ``(L, P)``/``(S, P)`` and absolute codes ``(L, d)``/``(S, d)``. Returns ``(L, d)``."""
        return self._update(x, self.attention(x, m, x_rope, m_rope, x_pe, m_pe))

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
        """Zero-padded batch ``x (B, L, d)``, ``m (B, S, d)``, ``key_mask (B, S)`` -> ``(B, L, d)``
        (see :meth:`MultiHeadLinearAttention.forward_padded`)."""
        return self._update(x, self.attention.forward_padded(x, m, key_mask, x_rope, m_rope, x_pe, m_pe))

    def _update(self, x: Tensor, attended: Tensor) -> Tensor:
        msg = self.norm1(attended)
        msg = self.norm2(self.mlp(torch.cat([x, msg], dim=-1)))
        return x + msg


class LinearTransformer(nn.Module):
    """Interleaved linear self/cross transformer over the points of the overlap region.

    Args:
        d: feature width (input and output), 256.
        num_heads: heads per layer, 4 (as the coarse level); ``d % num_heads == 0``.
        blocks: sequence of ``"self"``/``"cross"``; default ``["self", "cross"] * 3`` (N_f = 3).
        pe: ``"rope"`` | ``"absolute"`` | ``"none"``.
        pe_scale: ``s_pe`` (> 0), coordinates are divided by it (the fine voxel size).
        rope_in_cross: also rotate in cross layers (off by default: offsets between unaligned frames carry no meaning).
        abs_pe_num_frequencies: frequencies per axis of the absolute code; ``None`` means the
            RoPE count ``(d // num_heads) // 6``.
        eps: linear-attention denominator epsilon.
    """

    def __init__(
        self,
        d: int = 256,
        num_heads: int = 4,
        blocks: Sequence[str] = ("self", "cross") * 3,
        pe: str = "rope",
        pe_scale: float = 0.05,
        rope_in_cross: bool = False,
        abs_pe_num_frequencies: int | None = None,
        eps: float = 1e-6,
    ):
        super().__init__()
        blocks = list(blocks)
        bad = [b for b in blocks if b not in ("self", "cross")]
        if bad or not blocks:
            raise ValueError(f"LinearTransformer: blocks must be a non-empty list of 'self'/'cross', got {blocks!r}")
        if pe not in _PE_TYPES:
            raise ValueError(f"LinearTransformer: pe must be one of {_PE_TYPES}, got {pe!r}")
        if not (isinstance(pe_scale, (int, float)) and pe_scale > 0):
            raise ValueError(f"LinearTransformer: pe_scale must be a positive number, got {pe_scale!r}")
        if num_heads < 1 or d % num_heads != 0:
            raise ValueError(f"LinearTransformer: d must be divisible by num_heads, got d={d}, num_heads={num_heads}")
        self.d, self.num_heads, self.blocks = d, num_heads, blocks
        self.head_dim = d // num_heads
        self.pe, self.pe_scale, self.rope_in_cross = pe, float(pe_scale), bool(rope_in_cross)
        self.abs_pe_num_frequencies = (
            rope_num_pairs(self.head_dim) if abs_pe_num_frequencies is None else int(abs_pe_num_frequencies)
        )
        if pe == "absolute" and 6 * self.abs_pe_num_frequencies > d:
            raise ValueError(
                f"LinearTransformer: abs_pe_num_frequencies must be <= d // 6 = {d // 6}, "
                f"got {self.abs_pe_num_frequencies}"
            )
        self.layers = nn.ModuleList(LinearTransformerLayer(d, num_heads, eps) for _ in blocks)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Xavier-uniform on every matrix (LayerNorm affine stays 1/0)."""
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    @classmethod
    def from_config(cls, cfg) -> LinearTransformer:
        """Build from a :class:`oaaformer.config.Config` (``cfg.fine``, ``cfg.model.position_embedding``)."""
        f = cfg.fine
        return cls(
            d=f.hidden_dim,
            num_heads=f.num_heads,
            blocks=f.blocks,
            pe=cfg.model.position_embedding,
            pe_scale=fine_pe_scale(cfg),
            rope_in_cross=f.rope_in_cross,
            abs_pe_num_frequencies=getattr(f, "abs_pe_num_frequencies", None),
            eps=getattr(f, "attention_eps", 1e-6),
        )

    def _check(self, feats: Tensor, points: Tensor, name: str) -> None:
        if feats.dim() != 2 or feats.shape[1] != self.d:
            raise ValueError(f"LinearTransformer.forward: {name}_feats must be (N, {self.d}), got {tuple(feats.shape)}")
        if points.dim() != 2 or points.shape != (feats.shape[0], 3):
            raise ValueError(
                f"LinearTransformer.forward: {name}_points must be ({feats.shape[0]}, 3), got {tuple(points.shape)}"
            )

    def forward(
        self, ref_feats: Tensor, src_feats: Tensor, ref_points: Tensor, src_points: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Update the region features of one pair.

        Args:
            ref_feats: ``(m, d)`` float features of the ref region points.
            src_feats: ``(n, d)`` float features of the src region points.
            ref_points: ``(m, 3)`` float coordinates (ref frame).
            src_points: ``(n, 3)`` float coordinates (src frame).

        Returns:
            ``(ref_feats (m, d), src_feats (n, d))``, same dtype as the inputs.
        """
        self._check(ref_feats, ref_points, "ref")
        self._check(src_feats, src_points, "src")
        ref_rope = src_rope = ref_pe = src_pe = None
        if self.pe != "none":
            origin = _pair_corner(ref_points, src_points)
            if self.pe == "rope":
                ref_rope = rope_cos_sin(ref_points.detach(), self.head_dim, self.pe_scale, origin)
                src_rope = rope_cos_sin(src_points.detach(), self.head_dim, self.pe_scale, origin)
            else:
                nf = self.abs_pe_num_frequencies
                ref_pe = absolute_position_embedding(ref_points.detach(), self.d, self.pe_scale, nf, origin).to(
                    ref_feats.dtype
                )
                src_pe = absolute_position_embedding(src_points.detach(), self.d, self.pe_scale, nf, origin).to(
                    src_feats.dtype
                )
        cross_rope = self.rope_in_cross
        for block, layer in zip(self.blocks, self.layers):
            if block == "self":
                ref_feats = layer(ref_feats, ref_feats, ref_rope, ref_rope, ref_pe, ref_pe)
                src_feats = layer(src_feats, src_feats, src_rope, src_rope, src_pe, src_pe)
            else:
                rr, sr = (ref_rope, src_rope) if cross_rope else (None, None)
                ref_feats = layer(ref_feats, src_feats, rr, sr, ref_pe, src_pe)
                src_feats = layer(src_feats, ref_feats, sr, rr, src_pe, ref_pe)
        return ref_feats, src_feats

    def forward_pairs(
        self,
        ref_feats: Sequence[Tensor],
        src_feats: Sequence[Tensor],
        ref_points: Sequence[Tensor],
        src_points: Sequence[Tensor],
    ) -> list[tuple[Tensor, Tensor]]:
        """:meth:`forward` of B pairs (lists of per-pair region tensors) -> ``[(ref, src)] * B``.

        With B > 1 the 2B regions run as one zero-padded batch with key masks: each layer launches
        its kernels once per batch instead of 4B times (GPU training is bound by kernel launches).
        On a GPU a single pair runs so too: its two regions then share the self layers' launches.
        Each pair's result equals its own :meth:`forward`.
        """
        num_pairs = len(ref_feats)
        if not (len(src_feats) == len(ref_points) == len(src_points) == num_pairs):
            raise ValueError("LinearTransformer.forward_pairs: the four lists must have one entry per pair")
        if num_pairs == 0 or (num_pairs == 1 and not fewest_ops(ref_feats[0].device)):
            return [self(*args) for args in zip(ref_feats, src_feats, ref_points, src_points)]
        for i in range(num_pairs):
            self._check(ref_feats[i], ref_points[i], "ref")
            self._check(src_feats[i], src_points[i], "src")
        feats = list(ref_feats) + list(src_feats)
        sizes = [f.shape[0] for f in feats]
        mask = sequence_mask(sizes, feats[0].device)
        x = pad_rows(torch.cat(feats), sizes)  # (2B, L, d)
        rope = pe = None
        rr = sr = rp = sp = None  # the ref / src halves used by the cross layers
        if self.pe != "none":
            # coordinates relative to each pair's minimum corner (as forward), then one call for all
            corners = [_pair_corner(r, s) for r, s in zip(ref_points, src_points)]
            flat = torch.cat(
                [r.detach() - o for r, o in zip(ref_points, corners)]
                + [s.detach() - o for s, o in zip(src_points, corners)]
            )
            zero = flat.new_zeros(3)
            if self.pe == "rope":
                rope = tuple(pad_rows(c, sizes) for c in rope_cos_sin(flat, self.head_dim, self.pe_scale, zero))
                if self.rope_in_cross:
                    rr, sr = tuple(c[:num_pairs] for c in rope), tuple(c[num_pairs:] for c in rope)
            else:
                code = absolute_position_embedding(flat, self.d, self.pe_scale, self.abs_pe_num_frequencies, zero)
                pe = pad_rows(code.to(x.dtype), sizes)
                rp, sp = pe[:num_pairs], pe[num_pairs:]

        for block, layer in zip(self.blocks, self.layers):
            if block == "self":
                x = layer.forward_padded(x, x, mask, rope, rope, pe, pe)
            elif num_pairs == 1:  # one region per side: the unpadded layer needs no key mask
                n_r, n_s = sizes
                rr1, sr1 = (
                    (None, None) if rr is None else (tuple(c[0, :n_r] for c in rr), tuple(c[0, :n_s] for c in sr))
                )
                rp1, sp1 = (None, None) if rp is None else (rp[0, :n_r], sp[0, :n_s])
                ref = layer(x[0, :n_r], x[1, :n_s], rr1, sr1, rp1, sp1)
                x = pad_rows(torch.cat([ref, layer(x[1, :n_s], ref, sr1, rr1, sp1, rp1)]), sizes)
            else:  # sequential, ref first
                ref = layer.forward_padded(x[:num_pairs], x[num_pairs:], mask[num_pairs:], rr, sr, rp, sp)
                src = layer.forward_padded(x[num_pairs:], ref, mask[:num_pairs], sr, rr, sp, rp)
                x = torch.cat([ref, src])
        out = unpad_rows(x, sizes).split(sizes)
        return [(out[b], out[num_pairs + b]) for b in range(num_pairs)]

    def extra_repr(self) -> str:
        return (
            f"d={self.d}, num_heads={self.num_heads}, blocks={self.blocks}, pe={self.pe!r}, "
            f"pe_scale={self.pe_scale}, rope_in_cross={self.rope_in_cross}"
        )


def _pair_corner(ref_points: Tensor, src_points: Tensor) -> Tensor:
    """``(3,)`` minimum corner of a pair's two point sets (zeros when both are empty): the origin of
    its position codes, shared by both clouds."""
    both = torch.cat([ref_points, src_points], dim=0).detach()
    return both.amin(dim=0) if both.shape[0] else both.new_zeros(3)


def fine_pe_scale(cfg) -> float:
    """``s_pe`` for a config: ``cfg.fine.pe_scale`` or, when None, the fine level's voxel size
    ``init_voxel_size * 2 ** (fine_level - 1)`` (0.05 / 0.6 / 0.05 for 3DMatch / KITTI / ModelNet)."""
    if cfg.fine.pe_scale is not None:
        return float(cfg.fine.pe_scale)
    return float(cfg.backbone.init_voxel_size) * 2.0 ** (int(cfg.fine.fine_level) - 1)

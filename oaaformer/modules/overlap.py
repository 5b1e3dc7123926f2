"""Overlap region detection (paper Section 3.2, Eqs. 1-4) and the "MLP-directly" ablation head (Table 3 (a)).

Both heads map the coarse features ``H^Q (a, d)``, ``H^P (b, d)`` to overlap-aware features
``H_o`` and per-superpoint overlap scores ``O`` in ``[0, 1]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from .device_strategy import fewest_ops
from .geotransformer.attention import TransformerLayer
from .padding import pad_rows, sequence_mask, unpad_rows
from .precision import at_least_float32, float32_region


class OverlapRegionDetection(nn.Module):
    """ODM: token init by max-pooling, token update over its own cloud, feature update from the
    *other* cloud's token, weight map with the cloud's *own* token, overlap score.

    Layers are shared by the two clouds (GeoTr convention): ``token_layer`` (step 2),
    ``feature_layer`` (step 3), ``score`` (``W^O, b^O``). With a single key the step-3 softmax is
    identically 1, so ``feature_layer``'s query/key projections receive zero gradient (kept: the
    layer is the generic vanilla transformer layer the paper names).

    Args:
        d_model: d (256).
        num_heads: h (4).
        logit_scale: ``s`` of the weight map ``sigmoid(s H_o G_o^T)``; None: ``1/sqrt(d)``
            (docs/design.md, Design decisions).
    """

    def __init__(self, d_model: int, num_heads: int, logit_scale: float | None = None):
        super().__init__()
        self.token_layer = TransformerLayer(d_model, num_heads)
        self.feature_layer = TransformerLayer(d_model, num_heads)
        self.score = nn.Linear(d_model, 1)
        self.logit_scale = float(logit_scale) if logit_scale is not None else 1.0 / math.sqrt(d_model)

    def forward(
        self, ref_feats: torch.Tensor, src_feats: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Args:
            ref_feats: ``H^Q (a, d)``; src_feats: ``H^P (b, d)``.

        Returns:
            ``H_o^Q (a, d)``, ``H_o^P (b, d)``, ``O^Q (a,)``, ``O^P (b,)``.
        """
        ref_token = self.token_layer(ref_feats.max(dim=0, keepdim=True)[0], ref_feats)  # G_o^Q (1, d)
        src_token = self.token_layer(src_feats.max(dim=0, keepdim=True)[0], src_feats)  # G_o^P (1, d)
        ref_o = self.feature_layer(ref_feats, src_token)  # H_o^Q
        src_o = self.feature_layer(src_feats, ref_token)  # H_o^P
        return ref_o, src_o, self._scores(ref_o, ref_token), self._scores(src_o, src_token)

    def forward_pairs(self, ref_feats: Sequence[torch.Tensor], src_feats: Sequence[torch.Tensor]) -> list[tuple]:
        """:meth:`forward` of B pairs (lists) -> ``[(H_o^Q, H_o^P, O^Q, O^P)] * B``: the 2B clouds
        run as one zero-padded batch (one kernel launch per op instead of 2B; on a GPU also for a
        single pair, whose two clouds then share the launches); equal results."""
        num_pairs = len(ref_feats)
        if len(src_feats) != num_pairs:
            raise ValueError("OverlapRegionDetection.forward_pairs: ref_feats and src_feats need one entry per pair")
        if num_pairs == 0 or (num_pairs == 1 and not fewest_ops(ref_feats[0].device)):
            return [self(r, s) for r, s in zip(ref_feats, src_feats)]
        feats = list(ref_feats) + list(src_feats)
        sizes = [f.shape[0] for f in feats]
        mask = sequence_mask(sizes, feats[0].device)
        x = pad_rows(torch.cat(feats), sizes)  # (2B, L, d)
        pooled = x.masked_fill(~mask.unsqueeze(-1), float("-inf")).max(dim=1, keepdim=True)[0]
        tokens = self.token_layer.forward_padded(pooled, x, mask)  # (2B, 1, d)
        other = torch.cat([tokens[num_pairs:], tokens[:num_pairs]])  # the other cloud's token
        one_key = mask.new_ones(len(feats), 1)
        feats_o = self.feature_layer.forward_padded(x, other, one_key)  # (2B, L, d)
        own = unpad_rows(tokens.expand(-1, x.shape[1], -1), sizes)  # (sum n, d)
        flat_o = unpad_rows(feats_o, sizes)
        h, o = flat_o.split(sizes), self._scores(flat_o, own).split(sizes)
        return [(h[b], h[num_pairs + b], o[b], o[num_pairs + b]) for b in range(num_pairs)]

    def _scores(self, feats_o: torch.Tensor, own_token: torch.Tensor) -> torch.Tensor:
        """``feats_o (n, d)`` and the cloud's own token, ``(1, d)`` or one row per point ``(n, d)``
        -> overlap scores ``(n,)``."""
        # float32: bf16's sigmoid is exactly 1.0 from a logit of ~7 on, where the clamped BCE has no
        # gradient, so confident false positives would never be corrected (fp32 saturates past ~17)
        with float32_region(feats_o.device):
            feats_o, own_token = at_least_float32(feats_o), at_least_float32(own_token)
            w = torch.sigmoid(self.logit_scale * (feats_o * own_token).sum(-1, keepdim=True))  # (n, 1)
            return torch.sigmoid(self.score((1.0 + w) * feats_o)).squeeze(-1)


class OverlapMLPHead(nn.Module):
    """Ablation "MLP-directly": ``O = sigmoid(Linear(d,1)(ReLU(Linear(d,d)(H))))``, ``H_o = H``."""

    def __init__(self, d_model: int):
        super().__init__()
        self.hidden = nn.Linear(d_model, d_model)
        self.out = nn.Linear(d_model, 1)

    def forward(
        self, ref_feats: torch.Tensor, src_feats: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Same signature as :class:`OverlapRegionDetection`."""

        def score(h):
            hidden = F.relu(self.hidden(h))
            with float32_region(hidden.device):  # as in OverlapRegionDetection._scores
                return torch.sigmoid(self.out(at_least_float32(hidden))).squeeze(-1)

        return ref_feats, src_feats, score(ref_feats), score(src_feats)

    def forward_pairs(self, ref_feats: Sequence[torch.Tensor], src_feats: Sequence[torch.Tensor]) -> list[tuple]:
        """:meth:`forward` of B pairs at once (row-wise, so all rows go through together)."""
        num_pairs = len(ref_feats)
        if len(src_feats) != num_pairs:
            raise ValueError("OverlapMLPHead.forward_pairs: ref_feats and src_feats need one entry per pair")
        feats = list(ref_feats) + list(src_feats)
        sizes = [f.shape[0] for f in feats]
        _, _, scores, _ = self(torch.cat(feats), feats[0][:0])
        o = scores.split(sizes)
        return [(ref_feats[b], src_feats[b], o[b], o[num_pairs + b]) for b in range(num_pairs)]


def build_overlap_head(head: str, d_model: int, num_heads: int, logit_scale: float | None = None) -> nn.Module:
    """``head``: ``odm`` or ``mlp``."""
    if head == "odm":
        return OverlapRegionDetection(d_model, num_heads, logit_scale)
    if head == "mlp":
        return OverlapMLPHead(d_model)
    raise ValueError(f"build_overlap_head: head must be 'odm' or 'mlp', got {head!r}")

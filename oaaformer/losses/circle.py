"""Overlap-aware circle loss on the coarse features (paper Section 3.5 ``L_c``), on the post-ODM
``H_o`` (docs/design.md, Design decisions)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..modules.padding import sequence_mask


def feature_distances(ref_feats: torch.Tensor, src_feats: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """``d_rs = sqrt(max(eps, 2 - 2 h_r . h_s))`` for L2-normalised ``(..., a, d)``, ``(..., b, d)`` ->
    ``(..., a, b)``. The tiny floor keeps the sqrt differentiable at identical features."""
    return torch.sqrt(torch.clamp(2.0 - 2.0 * (ref_feats @ src_feats.transpose(-1, -2)), min=eps))


def overlap_aware_circle_loss(
    ref_feats: torch.Tensor,
    src_feats: torch.Tensor,
    gt_indices: torch.Tensor,
    gt_overlaps: torch.Tensor,
    positive_margin: float = 0.1,
    negative_margin: float = 1.4,
    positive_optimal: float = 0.1,
    negative_optimal: float = 1.4,
    log_scale: float = 24.0,
    positive_overlap: float = 0.1,
    strict_mask: bool = False,
) -> torch.Tensor:
    """GeoTransformer's overlap-aware circle loss.

    Rows are ref superpoints, columns src superpoints. ``o_rs`` is the overlap of the pair in A
    (0 elsewhere); positives ``o > positive_overlap`` weighted by ``sqrt(o)``, negatives ``o == 0``.
    Detached weights ``w^p = sqrt(o) max(0, d - O_p)`` and ``w^n = max(0, O_n - d)``; per row
    ``softplus(LSE[g w^p (d - D_p)] + LSE[g w^n (D_n - d)]) / g`` with the LSE over *all* columns
    (masked entries contribute exp(0), the reference behaviour; ``strict_mask=True`` restricts the
    LSE to positives / negatives). Loss = (mean over rows with >=1 positive and >=1 negative +
    the same over columns) / 2.

    Args:
        ref_feats ``(a, d)``, src_feats ``(b, d)``: L2-normalised features.
        gt_indices ``(|A|, 2) int64 [ref, src]``, gt_overlaps ``(|A|,)``: the set A.

    Returns:
        0-d tensor (0, still attached to the graph, when no row or column qualifies).
    """
    return overlap_aware_circle_loss_pairs(
        [ref_feats],
        [src_feats],
        [gt_indices],
        [gt_overlaps],
        positive_margin,
        negative_margin,
        positive_optimal,
        negative_optimal,
        log_scale,
        positive_overlap,
        strict_mask,
    )[0]


def overlap_aware_circle_loss_pairs(
    ref_feats: list[torch.Tensor],
    src_feats: list[torch.Tensor],
    gt_indices: list[torch.Tensor],
    gt_overlaps: list[torch.Tensor],
    positive_margin: float = 0.1,
    negative_margin: float = 1.4,
    positive_optimal: float = 0.1,
    negative_optimal: float = 1.4,
    log_scale: float = 24.0,
    positive_overlap: float = 0.1,
    strict_mask: bool = False,
) -> torch.Tensor:
    """:func:`overlap_aware_circle_loss` of B pairs at once (lists of the per-pair arguments) ->
    ``(B,)``, each entry the pair's loss (the single-pair function is this with B = 1). The pairs'
    distance matrices are zero-padded to one ``(B, a_max, b_max)`` batch whose pads are left out of
    every log-sum-exp and mean, so a batch costs a fixed number of kernels and no host
    synchronisation (GPU steps are host-bound)."""
    device = ref_feats[0].device
    R = torch.nn.utils.rnn.pad_sequence(list(ref_feats), batch_first=True)  # (B, a_max, d)
    S = torch.nn.utils.rnn.pad_sequence(list(src_feats), batch_first=True)  # (B, b_max, d)
    d = feature_distances(R, S)  # (B, a_max, b_max)
    rows_ok = sequence_mask([f.shape[0] for f in ref_feats], device)  # (B, a_max)
    cols_ok = sequence_mask([f.shape[0] for f in src_feats], device)  # (B, b_max)
    valid = rows_ok.unsqueeze(2) & cols_ok.unsqueeze(1)
    o = d.new_zeros(d.shape)
    pair = torch.cat(
        [torch.full((g.shape[0],), i, dtype=torch.long, device=d.device) for i, g in enumerate(gt_indices)]
    )
    gi = torch.cat(list(gt_indices))
    o[pair, gi[:, 0], gi[:, 1]] = torch.cat(list(gt_overlaps)).to(d.dtype)
    pos = o > positive_overlap
    neg = (o == 0) & valid
    with torch.no_grad():
        w_pos = torch.sqrt(o) * torch.clamp(d - positive_optimal, min=0.0) * pos
        w_neg = torch.clamp(negative_optimal - d, min=0.0) * neg
    lp = log_scale * w_pos * (d - positive_margin)
    ln = log_scale * w_neg * (negative_margin - d)
    # pads never enter a log-sum-exp (the per-pair matrix has no such entries); the masked_fill
    # backward zeroes whatever an all-masked row's log-sum-exp sends back
    lp = lp.masked_fill(~pos if strict_mask else ~valid, float("-inf"))
    ln = ln.masked_fill(~neg if strict_mask else ~valid, float("-inf"))
    terms = []
    for dim, ok in ((2, pos.any(2) & neg.any(2)), (1, pos.any(1) & neg.any(1))):  # rows, then columns
        loss = F.softplus(torch.logsumexp(lp, dim) + torch.logsumexp(ln, dim)) / log_scale
        count = ok.sum(1)
        terms.append(torch.where(ok, loss, 0.0).sum(1) / count.clamp(min=1))  # 0 where none qualifies
    return (terms[0] + terms[1]) / 2.0 + d.sum() * 0.0

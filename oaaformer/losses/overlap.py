"""Overlap BCE (paper Eq. 12, ``L_o``): ``(L_o^P + L_o^Q) / 2`` over superpoints with non-empty patches."""

from __future__ import annotations

import torch


def _bce_terms(scores: torch.Tensor, labels: torch.Tensor, pos_weight: float | None, eps: float) -> torch.Tensor:
    """Per-entry ``-(w y log O + (1 - y) log(1 - O))`` with ``O`` clamped to ``[eps, 1-eps]``."""
    o = torch.clamp(scores, eps, 1.0 - eps)
    y = labels.to(o.dtype)
    w = 1.0 if pos_weight is None else float(pos_weight)
    return -(w * y * torch.log(o) + (1.0 - y) * torch.log(1.0 - o))


def overlap_bce(
    scores: torch.Tensor,
    labels: torch.Tensor,
    mask: torch.Tensor | None = None,
    pos_weight: float | None = None,
    eps: float = 1e-7,
) -> torch.Tensor:
    """``-mean[w y log O + (1 - y) log(1 - O)]`` over ``mask`` with ``O`` clamped to ``[eps, 1-eps]``.

    Args:
        scores: ``(n,)`` overlap probabilities; labels: ``(n,)`` in {0, 1};
        mask: ``(n,) bool`` superpoints that count (None: all); pos_weight: ``w`` (None: 1).

    Returns:
        0-d tensor (0, attached, when the mask is empty).
    """
    if scores.shape != labels.shape:
        raise ValueError(
            f"overlap_bce: scores and labels must have the same shape, got "
            f"{tuple(scores.shape)} and {tuple(labels.shape)}"
        )
    if mask is not None:
        scores, labels = scores[mask], labels[mask]
    if scores.numel() == 0:
        return scores.sum() * 0.0
    return _bce_terms(scores, labels, pos_weight, eps).mean()


def overlap_loss(
    ref_scores: torch.Tensor,
    src_scores: torch.Tensor,
    ref_labels: torch.Tensor,
    src_labels: torch.Tensor,
    ref_mask: torch.Tensor | None = None,
    src_mask: torch.Tensor | None = None,
    pos_weight: float | None = None,
) -> torch.Tensor:
    """``L_o = (L_o^P + L_o^Q) / 2`` (``(a,)`` ref and ``(b,)`` src scores / labels / masks)."""
    return 0.5 * (
        overlap_bce(src_scores, src_labels, src_mask, pos_weight)
        + overlap_bce(ref_scores, ref_labels, ref_mask, pos_weight)
    )


def overlap_loss_pairs(
    ref_scores: list[torch.Tensor],
    src_scores: list[torch.Tensor],
    ref_labels: list[torch.Tensor],
    src_labels: list[torch.Tensor],
    ref_masks: list[torch.Tensor],
    src_masks: list[torch.Tensor],
    pos_weight: float | None = None,
    eps: float = 1e-7,
) -> torch.Tensor:
    """:func:`overlap_loss` of B pairs at once (lists of the per-pair arguments; masks required)
    -> ``(B,)``: all 2B clouds' superpoints in one pass, per-cloud masked means by segment sums
    (no boolean indexing, so no host synchronisation)."""
    B = len(ref_scores)
    clouds = list(src_scores) + list(ref_scores)
    scores = torch.cat(clouds)
    labels = torch.cat(list(src_labels) + list(ref_labels))
    mask = torch.cat(list(src_masks) + list(ref_masks)).to(scores.dtype)
    cloud = torch.repeat_interleave(
        torch.arange(2 * B, device=scores.device), torch.tensor([c.shape[0] for c in clouds], device=scores.device)
    )
    term = _bce_terms(scores, labels, pos_weight, eps) * mask
    total = scores.new_zeros(2 * B).index_add(0, cloud, term)
    count = scores.new_zeros(2 * B).index_add(0, cloud, mask)
    bce = total / count.clamp(min=1.0)  # 0 for a cloud with no superpoint
    return 0.5 * (bce[:B] + bce[B:]) + scores.sum() * 0.0

"""Fine point-matching loss ``L_f`` (paper Section 3.5): negative log-likelihood of the GT assignment.

For every supervised patch pair (ref patch ``q_u``, src patch ``p_v``) and the GT pose ``T``:

* ``gt_map[u, v] = ||q_u - T p_v|| < r_pos`` for valid ``u, v`` (r_pos = 0.05 / 0.6 / 0.05 m);
* a valid ref row with no GT match is labelled with the dustbin column ``(u, L)``;
* a valid src column with no GT match is labelled with the dustbin row ``(K, v)``;
* ``L_f = -mean(log_assign[labels])``, pooled over all labelled entries of all patch pairs.

With no labelled entry at all the loss is ``0`` (still attached to the graph).

Usage::

    loss = point_matching_loss(out["matching_scores"], ref_pts, src_pts, ref_masks, src_masks,
                               T_gt, positive_radius=cfg.loss.positive_radius)
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["fine_gt_map", "point_matching_labels", "point_matching_loss"]


def _check(
    ref_points: Tensor, src_points: Tensor, ref_masks: Tensor, src_masks: Tensor, transform: Tensor, fn: str
) -> None:
    if (
        ref_points.dim() != 3
        or ref_points.shape[2] != 3
        or src_points.dim() != 3
        or src_points.shape[2] != 3
        or src_points.shape[0] != ref_points.shape[0]
    ):
        raise ValueError(
            f"{fn}: ref_points/src_points must be (M, K, 3)/(M, L, 3), got "
            f"{tuple(ref_points.shape)} and {tuple(src_points.shape)}"
        )
    if ref_masks.shape != ref_points.shape[:2] or ref_masks.dtype != torch.bool:
        raise ValueError(
            f"{fn}: ref_masks must be {tuple(ref_points.shape[:2])} bool, got "
            f"{tuple(ref_masks.shape)} {ref_masks.dtype}"
        )
    if src_masks.shape != src_points.shape[:2] or src_masks.dtype != torch.bool:
        raise ValueError(
            f"{fn}: src_masks must be {tuple(src_points.shape[:2])} bool, got "
            f"{tuple(src_masks.shape)} {src_masks.dtype}"
        )
    if transform.shape != (4, 4):
        raise ValueError(f"{fn}: transform must be (4, 4) (src -> ref), got {tuple(transform.shape)}")


@torch.no_grad()
def fine_gt_map(
    ref_points: Tensor,
    src_points: Tensor,
    ref_masks: Tensor,
    src_masks: Tensor,
    transform: Tensor,
    positive_radius: float,
) -> Tensor:
    """Fine GT correspondences per patch pair.

    Args:
        ref_points: ``(M, K, 3)`` ref patch points; src_points: ``(M, L, 3)`` src patch points
            (src frame); ref_masks ``(M, K)`` / src_masks ``(M, L)`` bool validity.
        transform: ``(4, 4)`` GT pose mapping src onto ref.
        positive_radius: ``r_pos`` (strict ``<``).

    Returns:
        ``(M, K, L)`` bool.
    """
    _check(ref_points, src_points, ref_masks, src_masks, transform, "fine_gt_map")
    T = transform.to(ref_points.dtype)
    src_t = src_points @ T[:3, :3].T + T[:3, 3]
    sq = (ref_points.unsqueeze(2) - src_t.unsqueeze(1)).pow(2).sum(-1)  # (M, K, L)
    return (sq < float(positive_radius) ** 2) & ref_masks.unsqueeze(2) & src_masks.unsqueeze(1)


@torch.no_grad()
def point_matching_labels(
    ref_points: Tensor,
    src_points: Tensor,
    ref_masks: Tensor,
    src_masks: Tensor,
    transform: Tensor,
    positive_radius: float,
) -> Tensor:
    """Labelled entries of the ``(M, K+1, L+1)`` log-assignment (GT map + dustbin labels), bool."""
    gt = fine_gt_map(ref_points, src_points, ref_masks, src_masks, transform, positive_radius)
    M, K, L = gt.shape
    labels = torch.zeros(M, K + 1, L + 1, dtype=torch.bool, device=gt.device)
    labels[:, :K, :L] = gt
    labels[:, :K, L] = ref_masks & ~gt.any(dim=2)
    labels[:, K, :L] = src_masks & ~gt.any(dim=1)
    return labels


def point_matching_loss(
    matching_scores: Tensor,
    ref_points: Tensor,
    src_points: Tensor,
    ref_masks: Tensor,
    src_masks: Tensor,
    transform: Tensor,
    positive_radius: float,
) -> Tensor:
    """``L_f``: mean negative log-assignment over the labelled entries.

    Args:
        matching_scores: ``(M, K+1, L+1)`` float log-assignment (Sinkhorn output, with dustbins).
        ref_points, src_points, ref_masks, src_masks, transform, positive_radius: as in
            :func:`fine_gt_map` (``PatchBatch`` fields; the GT pose of the pair).

    Returns:
        0-d float tensor (differentiable w.r.t. ``matching_scores``).
    """
    M, K, L = ref_points.shape[0], ref_points.shape[1], src_points.shape[1]
    if matching_scores.shape != (M, K + 1, L + 1):
        raise ValueError(
            f"point_matching_loss: matching_scores must be ({M}, {K + 1}, {L + 1}), got {tuple(matching_scores.shape)}"
        )
    labels = point_matching_labels(ref_points, src_points, ref_masks, src_masks, transform, positive_radius)
    if not bool(labels.any()):
        return matching_scores.sum() * 0.0
    return -matching_scores[labels].mean()

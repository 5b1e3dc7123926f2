"""Losses (paper Section 3.5): ``L = L_c + L_f + 0.5 L_o`` (weights from ``cfg.loss``).

``compute_loss(out, batch, cfg)`` takes the model output of a forward pass that computed GT
targets (training mode, or ``compute_gt=True``) and the batch (for ``transform``).
"""

from __future__ import annotations

from typing import Any

import torch

from .circle import overlap_aware_circle_loss, overlap_aware_circle_loss_pairs
from .overlap import overlap_bce, overlap_loss, overlap_loss_pairs

__all__ = [
    "compute_loss",
    "overlap_aware_circle_loss",
    "overlap_aware_circle_loss_pairs",
    "overlap_bce",
    "overlap_loss",
    "overlap_loss_pairs",
]

_GT_KEYS = ("gt_node_corr_indices", "gt_node_corr_overlaps", "ref_overlap_labels", "src_overlap_labels")


def compute_loss(out: dict[str, Any], batch: dict[str, Any], cfg) -> dict[str, torch.Tensor]:
    """Total and named losses, averaged over the pairs of the batch.

    Args:
        out: ``OAAFormer.forward`` output (B == 1: the pair dict; B > 1: ``out["pairs"]``).
        batch: the collated batch (``transform (B, 4, 4)``).
        cfg: the config (``cfg.loss``, ``cfg.model.overlap_detection``).

    Returns:
        ``{"loss", "coarse", "fine", "overlap"}`` 0-d tensors; ``overlap`` is 0 (and not in the
        total) when the overlap head is off.
    """
    from .point_matching import point_matching_loss

    pairs = out["pairs"] if "pairs" in out else [out]
    if "transform" not in batch or batch["transform"] is None:
        raise ValueError("compute_loss: batch['transform'] is required")
    missing = [k for k in _GT_KEYS if k not in pairs[0]]
    if missing:
        raise ValueError(
            f"compute_loss: model output lacks GT targets {missing}; run the model in "
            f"training mode or with compute_gt=True"
        )
    lc = cfg.loss
    transforms = batch["transform"]
    # coarse and overlap terms of all pairs in one padded pass each (each entry equals the
    # per-pair loss; GPU steps are bound by kernel launches); the fine term per pair
    l_c = overlap_aware_circle_loss_pairs(
        [p["ref_feats_c"] for p in pairs],
        [p["src_feats_c"] for p in pairs],
        [p["gt_node_corr_indices"] for p in pairs],
        [p["gt_node_corr_overlaps"] for p in pairs],
        lc.positive_margin,
        lc.negative_margin,
        lc.positive_optimal,
        lc.negative_optimal,
        lc.log_scale,
        lc.positive_overlap,
        lc.strict_mask,
    ).mean()
    fine = []
    for b, p in enumerate(pairs):
        t = transforms[b].to(p["matching_scores"].device)
        fine.append(
            point_matching_loss(
                p["matching_scores"],
                p["ref_node_corr_knn_points"],
                p["src_node_corr_knn_points"],
                p["ref_node_corr_knn_masks"],
                p["src_node_corr_knn_masks"],
                t,
                lc.positive_radius,
            )
        )
    l_f = torch.stack(fine).mean()
    l_o = l_c.new_zeros(())
    if cfg.model.overlap_detection:
        l_o = overlap_loss_pairs(
            [p["ref_overlap"] for p in pairs],
            [p["src_overlap"] for p in pairs],
            [p["ref_overlap_labels"] for p in pairs],
            [p["src_overlap_labels"] for p in pairs],
            [p["ref_node_masks"] for p in pairs],
            [p["src_node_masks"] for p in pairs],
            lc.overlap_pos_weight,
        ).mean()
    total = lc.weight_coarse * l_c + lc.weight_fine * l_f
    if cfg.model.overlap_detection:
        total = total + lc.weight_overlap * l_o
    return {"loss": total, "coarse": l_c, "fine": l_f, "overlap": l_o}

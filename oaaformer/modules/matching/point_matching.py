"""Patch-level point matching (paper Section 3.3, hard matching): gather patches, score them, extract correspondences.

Pipeline for one pair (M coarse matches, K points per patch, feature width d)::

    feats = scatter_region_features(feats_f, region, region_feats)   # LTM features in the region,
                                                                     # backbone features elsewhere
    pb = gather_patches(coarse_matches, ref_patch_idx, ref_patch_mask, src_patch_idx,
                        src_patch_mask, ref_points_f, src_points_f, ref_feats, src_feats)
    scores = patch_similarity(pb.ref_feats, pb.src_feats)             # (M, K, K) / sqrt(d)
    log_assign = LearnableLogOptimalTransport(100)(scores, pb.ref_masks, pb.src_masks)
    corr = extract_correspondences(log_assign, pb, topk=3, threshold=0.05, mutual=True)

Extraction (no gradient): ``Pi = exp(log_assign)[:, :K, :K]`` (dustbins dropped); an entry is kept
from the ref side if it is among its row's top-k and ``> threshold``, from the src side if among
its column's top-k and ``> threshold``; mutual mode ANDs the sides (else OR), and both points must
be valid. ``Z^C`` is the ``Pi`` value. Patches are disjoint per cloud, so no duplicates arise.

Padding follows the package's convention (docs/design.md, Conventions): patch indices padded with
the fine point count, shadow rows of zero features and coordinates ``1e6`` (far from everything,
so an unmasked pad cannot match).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from ..precision import float32_region

__all__ = [
    "PatchBatch",
    "Correspondences",
    "scatter_region_features",
    "gather_patches",
    "patch_similarity",
    "extract_correspondences",
    "PAD_COORDINATE",
]

PAD_COORDINATE = 1e6  # coordinates of the shadow point


class PatchBatch(NamedTuple):
    """Gathered patch pairs (one entry per coarse match).

    ref_points: ``(M, K, 3)`` float; ref patch coordinates (pads at ``1e6``).
    src_points: ``(M, L, 3)`` float; src patch coordinates (src frame).
    ref_masks: ``(M, K)`` bool; valid ref patch points.
    src_masks: ``(M, L)`` bool.
    ref_indices: ``(M, K)`` int64 into the ref fine points (pads = ``m``).
    src_indices: ``(M, L)`` int64 into the src fine points (pads = ``n``).
    ref_feats: ``(M, K, d)`` float (pads zero).
    src_feats: ``(M, L, d)`` float.
    """

    ref_points: Tensor
    src_points: Tensor
    ref_masks: Tensor
    src_masks: Tensor
    ref_indices: Tensor
    src_indices: Tensor
    ref_feats: Tensor
    src_feats: Tensor


class Correspondences(NamedTuple):
    """Hard-matching output, ordered by (patch, ref slot, src slot).

    ref_corr_points: ``(C, 3)`` float; src_corr_points: ``(C, 3)`` float (src frame);
    corr_scores: ``(C,)`` float ``Z^C``; ref_corr_indices / src_corr_indices: ``(C,)`` int64 into
    the fine points; corr_patch: ``(C,)`` int64, the coarse match each one came from.
    """

    ref_corr_points: Tensor
    src_corr_points: Tensor
    corr_scores: Tensor
    ref_corr_indices: Tensor
    src_corr_indices: Tensor
    corr_patch: Tensor


def scatter_region_features(feats_f: Tensor, region: Tensor | None, region_feats: Tensor | None) -> Tensor:
    """Backbone fine features with the region rows replaced by their LTM features.

    Args:
        feats_f: ``(m, d)`` backbone fine features of one cloud.
        region: ``(r,)`` int64 fine-point indices (unique), or None (no LTM: returns ``feats_f``).
        region_feats: ``(r, d)`` LTM output for those points.

    Returns:
        ``(m, d)``, differentiable w.r.t. both inputs (out of place).
    """
    if region is None:
        return feats_f
    if region_feats is None or region_feats.shape != (region.shape[0], feats_f.shape[1]):
        raise ValueError(
            f"scatter_region_features: region_feats must be ({region.shape[0]}, "
            f"{feats_f.shape[1]}), got "
            f"{None if region_feats is None else tuple(region_feats.shape)}"
        )
    return feats_f.index_copy(0, region, region_feats.to(feats_f.dtype))


def _check_patch_tables(idx: Tensor, mask: Tensor, points: Tensor, feats: Tensor, name: str) -> None:
    fn = "gather_patches"
    if idx.dim() != 2 or idx.dtype != torch.int64:
        raise ValueError(f"{fn}: {name}_patch_idx must be (a, K) int64, got {tuple(idx.shape)} {idx.dtype}")
    if mask.shape != idx.shape or mask.dtype != torch.bool:
        raise ValueError(
            f"{fn}: {name}_patch_mask must be {tuple(idx.shape)} bool, got {tuple(mask.shape)} {mask.dtype}"
        )
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"{fn}: {name}_points_f must be (N, 3), got {tuple(points.shape)}")
    if feats.dim() != 2 or feats.shape[0] != points.shape[0]:
        raise ValueError(f"{fn}: {name}_feats_f must be ({points.shape[0]}, d), got {tuple(feats.shape)}")


def gather_patches(
    coarse_matches: Tensor,
    ref_patch_idx: Tensor,
    ref_patch_mask: Tensor,
    src_patch_idx: Tensor,
    src_patch_mask: Tensor,
    ref_points_f: Tensor,
    src_points_f: Tensor,
    ref_feats_f: Tensor,
    src_feats_f: Tensor,
    ref_region: Tensor | None = None,
    ref_region_feats: Tensor | None = None,
    src_region: Tensor | None = None,
    src_region_feats: Tensor | None = None,
) -> PatchBatch:
    """Gather the patch points, masks, indices and features of each coarse match.

    Args:
        coarse_matches: ``(M, 2)`` int64 ``[ref_node, src_node]``.
        ref_patch_idx / ref_patch_mask: ``(a, K)`` int64 / bool (partition of the ref cloud).
        src_patch_idx / src_patch_mask: ``(b, L)`` int64 / bool.
        ref_points_f / src_points_f: ``(m, 3)`` / ``(n, 3)`` fine points.
        ref_feats_f / src_feats_f: ``(m, d)`` / ``(n, d)`` backbone fine features.
        ref_region, ref_region_feats: optional ``(r,)`` int64 region and ``(r, d)`` LTM features;
            points outside the region keep their backbone feature. Same for src.

    Returns:
        :class:`PatchBatch` (gradients flow to the features).
    """
    _check_patch_tables(ref_patch_idx, ref_patch_mask, ref_points_f, ref_feats_f, "ref")
    _check_patch_tables(src_patch_idx, src_patch_mask, src_points_f, src_feats_f, "src")
    if coarse_matches.dim() != 2 or coarse_matches.shape[1] != 2 or coarse_matches.dtype != torch.int64:
        raise ValueError(
            f"gather_patches: coarse_matches must be (M, 2) int64, got "
            f"{tuple(coarse_matches.shape)} {coarse_matches.dtype}"
        )
    if ref_feats_f.shape[1] != src_feats_f.shape[1]:
        raise ValueError(
            f"gather_patches: ref and src features must have the same width, got "
            f"{ref_feats_f.shape[1]} and {src_feats_f.shape[1]}"
        )
    ref_nodes, src_nodes = coarse_matches[:, 0], coarse_matches[:, 1]
    ref_feats = scatter_region_features(ref_feats_f, ref_region, ref_region_feats)
    src_feats = scatter_region_features(src_feats_f, src_region, src_region_feats)

    def gather(idx_table, mask_table, nodes, points, feats):
        idx = idx_table[nodes]  # (M, K), pads = N
        mask = mask_table[nodes]
        pad_pt = points.new_full((1, 3), PAD_COORDINATE)
        pts = torch.cat([points, pad_pt], 0)[idx]  # shadow row for the pad index
        fts = torch.cat([feats, feats.new_zeros(1, feats.shape[1])], 0)[idx]
        return idx, mask, pts, fts

    r_idx, r_mask, r_pts, r_fts = gather(ref_patch_idx, ref_patch_mask, ref_nodes, ref_points_f, ref_feats)
    s_idx, s_mask, s_pts, s_fts = gather(src_patch_idx, src_patch_mask, src_nodes, src_points_f, src_feats)
    return PatchBatch(r_pts, s_pts, r_mask, s_mask, r_idx, s_idx, r_fts, s_fts)


def patch_similarity(ref_feats: Tensor, src_feats: Tensor) -> Tensor:
    """Scores ``F^Q F^P^T / sqrt(d)``: ``(M, K, d), (M, L, d) -> (M, K, L)``."""
    if ref_feats.dim() != 3 or src_feats.dim() != 3 or ref_feats.shape[::2] != src_feats.shape[::2]:
        raise ValueError(
            f"patch_similarity: expected (M, K, d) and (M, L, d), got "
            f"{tuple(ref_feats.shape)} and {tuple(src_feats.shape)}"
        )
    # float32 even under a bf16 autocast: the scores feed 100 Sinkhorn rounds (run in float32) and a
    # bf16 product would round them by ~0.4 %; the product is small (M x K x L x d)
    with float32_region(ref_feats.device):
        dtype = torch.float64 if ref_feats.dtype == torch.float64 else torch.float32
        return torch.einsum("mkd,mld->mkl", ref_feats.to(dtype), src_feats.to(dtype)) / math.sqrt(ref_feats.shape[-1])


@torch.no_grad()
def extract_correspondences(
    matching_scores: Tensor, patches: PatchBatch, topk: int = 3, threshold: float = 0.05, mutual: bool = True
) -> Correspondences:
    """Hard matching on the Sinkhorn output, without gradient.

    Args:
        matching_scores: ``(M, K+1, L+1)`` log-assignment from
            :class:`~oaaformer.modules.matching.sinkhorn.LearnableLogOptimalTransport`.
        patches: the :class:`PatchBatch` the scores were computed on (points, masks, indices).
        topk: ``k_f`` per row and per column (3; KITTI 2); clamped to the patch size.
        threshold: confidence threshold, strict ``>`` (0.05).
        mutual: AND of the ref-side and src-side selections (else OR).

    Returns:
        :class:`Correspondences` with ``C`` entries, ordered by (patch, ref slot, src slot).
    """
    ref_masks, src_masks = patches.ref_masks, patches.src_masks
    M, K = ref_masks.shape
    L = src_masks.shape[1]
    if matching_scores.shape != (M, K + 1, L + 1):
        raise ValueError(
            f"extract_correspondences: matching_scores must be ({M}, {K + 1}, {L + 1}) "
            f"(with dustbins), got {tuple(matching_scores.shape)}"
        )
    if not (isinstance(topk, int) and topk >= 1):
        raise ValueError(f"extract_correspondences: topk must be a positive int, got {topk!r}")
    pi = torch.exp(matching_scores[:, :K, :L].float())  # (M, K, L)
    if K == 0 or L == 0 or M == 0:
        keep = torch.zeros(M, K, L, dtype=torch.bool, device=pi.device)
    else:
        kr, kc = min(topk, L), min(topk, K)
        row_top = torch.zeros_like(pi, dtype=torch.bool).scatter_(2, pi.topk(kr, dim=2).indices, True)
        col_top = torch.zeros_like(pi, dtype=torch.bool).scatter_(1, pi.topk(kc, dim=1).indices, True)
        above = pi > threshold
        ref_side, src_side = row_top & above, col_top & above
        keep = (ref_side & src_side) if mutual else (ref_side | src_side)
        keep &= ref_masks.unsqueeze(2) & src_masks.unsqueeze(1)
    b, i, j = torch.nonzero(keep, as_tuple=True)
    return Correspondences(
        ref_corr_points=patches.ref_points[b, i],
        src_corr_points=patches.src_points[b, j],
        corr_scores=pi[b, i, j],
        ref_corr_indices=patches.ref_indices[b, i],
        src_corr_indices=patches.src_indices[b, j],
        corr_patch=b,
    )

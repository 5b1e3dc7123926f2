"""Ground truth during training / evaluation: superpoint overlaps (set A), overlap
labels and the GT coarse matches sampled for the fine stage. Everything is gradient-free and
pairwise only over superpoints (patch-pair distances are chunked)."""

from __future__ import annotations

from typing import NamedTuple

import torch


class NodeCorrespondences(NamedTuple):
    """``indices (|A|, 2) int64 [ref_node, src_node]`` and ``overlaps (|A|,)`` in (0, 1]."""

    indices: torch.Tensor
    overlaps: torch.Tensor


def apply_transform(points: torch.Tensor, transform: torch.Tensor) -> torch.Tensor:
    """``points (..., 3)`` mapped by ``transform (4, 4)``: ``p @ R^T + t``."""
    return points @ transform[:3, :3].t() + transform[:3, 3]


@torch.no_grad()
def superpoint_overlaps(
    ref_nodes: torch.Tensor,
    src_nodes: torch.Tensor,
    ref_patch_points: torch.Tensor,
    src_patch_points: torch.Tensor,
    ref_patch_mask: torch.Tensor,
    src_patch_mask: torch.Tensor,
    transform: torch.Tensor,
    matching_radius: float,
    chunk_elements: int = 1 << 24,
) -> NodeCorrespondences:
    """Set A: the superpoint pairs whose patches overlap (GeoTransformer's ground-truth coarse matches).

    Source nodes and patches are moved by ``transform``. Candidates satisfy
    ``r_j + r_i + r_m > |q_j - p_i|`` (r = patch radius) with both patches non-empty. For each
    candidate, ``overlap = (frac of valid ref-patch points with a src-patch point within r_m +
    the same for src) / 2``; A keeps the pairs with overlap > 0.

    Args:
        ref_nodes ``(a, 3)``, src_nodes ``(b, 3)``: superpoints in their own frames.
        ref_patch_points ``(a, K, 3)``, src_patch_points ``(b, K, 3)``: patch points (pads arbitrary).
        ref_patch_mask ``(a, K)``, src_patch_mask ``(b, K)``: bool validity.
        transform: ``(4, 4)`` src -> ref.
        matching_radius: r_m.

    Returns:
        :class:`NodeCorrespondences`, rows sorted by (ref, src).
    """
    transform = transform.to(ref_nodes.dtype)
    src_nodes = apply_transform(src_nodes, transform)
    src_patch_points = apply_transform(src_patch_points, transform)
    ref_rad = (
        (torch.linalg.norm(ref_patch_points - ref_nodes[:, None], dim=-1) * ref_patch_mask).amax(1)
        if ref_patch_points.shape[1]
        else ref_nodes.new_zeros(ref_nodes.shape[0])
    )
    src_rad = (
        (torch.linalg.norm(src_patch_points - src_nodes[:, None], dim=-1) * src_patch_mask).amax(1)
        if src_patch_points.shape[1]
        else src_nodes.new_zeros(src_nodes.shape[0])
    )
    ref_ok = ref_patch_mask.any(1)
    src_ok = src_patch_mask.any(1)
    dist = torch.linalg.norm(ref_nodes[:, None, :] - src_nodes[None, :, :], dim=-1)  # (a, b) superpoints
    cand = (ref_rad[:, None] + src_rad[None, :] + matching_radius - dist > 0) & ref_ok[:, None] & src_ok[None, :]
    rj, si = torch.nonzero(cand, as_tuple=True)
    k = ref_patch_points.shape[1] * src_patch_points.shape[1]
    chunk = max(1, chunk_elements // max(1, 3 * k))
    r2 = matching_radius**2
    overlaps = []
    for s in range(0, rj.numel(), chunk):
        a_idx, b_idx = rj[s : s + chunk], si[s : s + chunk]
        rp, sp = ref_patch_points[a_idx], src_patch_points[b_idx]
        rm, sm = ref_patch_mask[a_idx], src_patch_mask[b_idx]
        d2 = ((rp[:, :, None, :] - sp[:, None, :, :]) ** 2).sum(-1)  # (c, K, K)
        close = (d2 < r2) & rm[:, :, None] & sm[:, None, :]
        ref_frac = close.any(2).sum(1).to(rp.dtype) / rm.sum(1).to(rp.dtype)
        src_frac = close.any(1).sum(1).to(rp.dtype) / sm.sum(1).to(rp.dtype)
        overlaps.append((ref_frac + src_frac) / 2)
    if not overlaps:
        return NodeCorrespondences(
            torch.zeros((0, 2), dtype=torch.long, device=ref_nodes.device), ref_nodes.new_zeros((0,))
        )
    ov = torch.cat(overlaps)
    keep = ov > 0
    return NodeCorrespondences(torch.stack([rj[keep], si[keep]], 1), ov[keep])


@torch.no_grad()
def overlap_labels(corr: NodeCorrespondences, num_ref: int, num_src: int, label_overlap: float = 0.0):
    """Overlap labels (paper Eq. 13): ``ō = 1`` for superpoints on either side of a pair of A with overlap >
    ``label_overlap``. Returns ``ref_labels (a,)``, ``src_labels (b,)`` float32 in {0, 1}."""
    sel = corr.indices[corr.overlaps > label_overlap]
    ref = corr.overlaps.new_zeros((num_ref,))
    src = corr.overlaps.new_zeros((num_src,))
    ref[sel[:, 0]] = 1.0
    src[sel[:, 1]] = 1.0
    return ref, src


@torch.no_grad()
def sample_gt_matches(
    corr: NodeCorrespondences, num_targets: int, overlap_threshold: float, generator: torch.Generator | None = None
) -> NodeCorrespondences:
    """Coarse targets of the fine stage: the pairs of A with overlap > ``overlap_threshold``; at most ``num_targets``
    of them drawn at random without replacement (``generator``: a CPU torch.Generator or None for
    the global RNG)."""
    keep = corr.overlaps > overlap_threshold
    idx, ov = corr.indices[keep], corr.overlaps[keep]
    if idx.shape[0] > num_targets:
        sel = torch.randperm(idx.shape[0], generator=generator)[:num_targets].to(idx.device)
        idx, ov = idx[sel], ov[sel]
    return NodeCorrespondences(idx, ov)

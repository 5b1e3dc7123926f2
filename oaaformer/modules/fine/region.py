"""Region selection for the fine level (paper Section 3.3): which fine points enter the LTM.

Per cloud, the region is the sorted set of fine points in the patches of the selected
superpoints::

    region = unique(patch_idx[selected][patch_mask[selected]])      # ascending int64

Selected superpoints (``source``):

* ``"pred"``: predicted overlap ``O > theta_o``; with the ODM off (``overlap_scores=None``) the
  superpoints of the coarse matches (``matched_nodes``);
* ``"gt"``: the superpoints of the sampled GT matches (``gt_nodes``);
* ``"union"`` (training default): ``pred`` OR ``gt`` (GT optional), so every supervised patch
  gets LTM features.

Guard: if the region comes out empty, take the top 10 % (``guard_ratio``, at least one) of the
non-empty superpoints by ``O``; without overlap scores, every non-empty superpoint.

Usage::

    sel = select_region(patch_idx, patch_mask, overlap_scores=O, theta_o=0.5)
    ref_region = sel.indices            # (r,) int64 into the fine points
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["RegionSelection", "region_from_nodes", "select_region"]

_SOURCES = ("pred", "gt", "union")


class RegionSelection(NamedTuple):
    """Output of :func:`select_region`.

    indices: ``(r,)`` int64, sorted unique fine-point indices (into the cloud's fine points).
    node_selection: ``(a,)`` bool, the superpoints whose patches were taken.
    guard_used: True when the empty-region guard fired (log it).
    """

    indices: Tensor
    node_selection: Tensor
    guard_used: bool


def _check_patches(patch_idx: Tensor, patch_mask: Tensor, fn: str) -> None:
    if patch_idx.dim() != 2 or patch_idx.dtype != torch.int64:
        raise ValueError(f"{fn}: patch_idx must be (a, K) int64, got {tuple(patch_idx.shape)} {patch_idx.dtype}")
    if patch_mask.shape != patch_idx.shape or patch_mask.dtype != torch.bool:
        raise ValueError(
            f"{fn}: patch_mask must be {tuple(patch_idx.shape)} bool, got {tuple(patch_mask.shape)} {patch_mask.dtype}"
        )


def region_from_nodes(node_selection: Tensor, patch_idx: Tensor, patch_mask: Tensor) -> Tensor:
    """Sorted unique valid patch points of the selected superpoints.

    Args:
        node_selection: ``(a,)`` bool.
        patch_idx: ``(a, K)`` int64 (padded entries are masked out).
        patch_mask: ``(a, K)`` bool.

    Returns:
        ``(r,)`` int64, ascending.
    """
    _check_patches(patch_idx, patch_mask, "region_from_nodes")
    if node_selection.shape != patch_idx.shape[:1] or node_selection.dtype != torch.bool:
        raise ValueError(
            f"region_from_nodes: node_selection must be ({patch_idx.shape[0]},) bool, "
            f"got {tuple(node_selection.shape)} {node_selection.dtype}"
        )
    idx = patch_idx[node_selection][patch_mask[node_selection]]
    return torch.unique(idx, sorted=True)


def _membership(nodes: Tensor, a: int, device, name: str) -> Tensor:
    nodes = torch.as_tensor(nodes, device=device).reshape(-1).long()
    if nodes.numel() and (int(nodes.min()) < 0 or int(nodes.max()) >= a):
        raise ValueError(
            f"select_region: {name} must index [0, {a}), got range [{int(nodes.min())}, {int(nodes.max())}]"
        )
    sel = torch.zeros(a, dtype=torch.bool, device=device)
    sel[nodes] = True
    return sel


def select_region(
    patch_idx: Tensor,
    patch_mask: Tensor,
    overlap_scores: Tensor | None = None,
    theta_o: float = 0.5,
    gt_nodes: Tensor | None = None,
    matched_nodes: Tensor | None = None,
    source: str = "pred",
    guard_ratio: float = 0.1,
) -> RegionSelection:
    """Fine points of one cloud that enter the LTM.

    Args:
        patch_idx: ``(a, K)`` int64 patch point indices (padded with the fine point count).
        patch_mask: ``(a, K)`` bool validity.
        overlap_scores: ``(a,)`` float ODM scores ``O``, or None when the ODM is off.
        theta_o: overlap threshold (0.5).
        gt_nodes: ``(G,)`` int64 superpoints of this cloud in the sampled GT matches (training).
        matched_nodes: ``(M,)`` int64 superpoints of this cloud in the coarse matches (used for
            ``pred`` when ``overlap_scores`` is None).
        source: ``"pred"`` | ``"gt"`` | ``"union"``.
        guard_ratio: fraction of non-empty superpoints taken by the empty-region guard.

    Returns:
        :class:`RegionSelection` (``indices (r,) int64`` ascending, ``node_selection (a,) bool``,
        ``guard_used``). ``r == 0`` only if every patch is empty.
    """
    _check_patches(patch_idx, patch_mask, "select_region")
    if source not in _SOURCES:
        raise ValueError(f"select_region: source must be one of {_SOURCES}, got {source!r}")
    a, device = patch_idx.shape[0], patch_idx.device
    if overlap_scores is not None and overlap_scores.shape != (a,):
        raise ValueError(f"select_region: overlap_scores must be ({a},), got {tuple(overlap_scores.shape)}")
    if source == "gt" and gt_nodes is None:
        raise ValueError("select_region: source='gt' needs gt_nodes")

    def pred() -> Tensor:
        if overlap_scores is not None:
            return overlap_scores.detach() > theta_o
        if matched_nodes is None:
            raise ValueError("select_region: source='pred'/'union' needs overlap_scores or matched_nodes")
        return _membership(matched_nodes, a, device, "matched_nodes")

    if source == "gt":
        nodes = _membership(gt_nodes, a, device, "gt_nodes")
    elif source == "pred":
        nodes = pred()
    else:
        nodes = pred()
        if gt_nodes is not None:
            nodes = nodes | _membership(gt_nodes, a, device, "gt_nodes")
    region = region_from_nodes(nodes, patch_idx, patch_mask)
    if region.numel() > 0:
        return RegionSelection(region, nodes, False)

    # Guard: the top guard_ratio of the non-empty superpoints by O (all of them without O).
    non_empty = patch_mask.any(dim=1)
    num = int(non_empty.sum())
    nodes = non_empty.clone()
    if overlap_scores is not None and num > 0:
        take = max(1, math.ceil(guard_ratio * num))
        score = overlap_scores.detach().float().masked_fill(~non_empty, float("-inf"))
        top = torch.topk(score, take).indices
        nodes = torch.zeros(a, dtype=torch.bool, device=device)
        nodes[top] = True
    return RegionSelection(region_from_nodes(nodes, patch_idx, patch_mask), nodes, True)

"""Point-to-node partition without any (points x nodes) table beyond a chunk."""

from __future__ import annotations

from typing import NamedTuple

import torch

from .indexing import index_rows


class Partition(NamedTuple):
    """One cloud's patches.

    ``point_to_node (m,) int64`` nearest superpoint of each fine point; ``node_masks (a,) bool``
    (patch non-empty); ``patch_idx (a, K') int64`` the K nearest assigned points of each superpoint,
    sorted by distance, padded with ``m``; ``patch_mask (a, K') bool`` (``patch_idx < m``). The
    valid slots of a patch are a prefix, and the width ``K' = min(K, largest patch)`` drops the
    columns that would be padding in every patch (e.g. ModelNet's K = 128 for patches of at most
    ~20 points): everything downstream masks pads, so only the cost changes.
    """

    point_to_node: torch.Tensor
    node_masks: torch.Tensor
    patch_idx: torch.Tensor
    patch_mask: torch.Tensor


@torch.no_grad()
def nearest_node(points: torch.Tensor, nodes: torch.Tensor, chunk_elements: int = 1 << 24):
    """Nearest node of every point (ties to the lower node index), chunked over points.

    Args:
        points ``(m, 3)``, nodes ``(a, 3)`` (a >= 1).

    Returns:
        ``index (m,) int64`` and ``sqdist (m,)``.
    """
    m, a = points.shape[0], nodes.shape[0]
    chunk = max(1, chunk_elements // max(1, 3 * a))
    idx, dist = [], []
    for s in range(0, m, chunk):
        d2 = ((points[s : s + chunk, None, :] - nodes[None, :, :]) ** 2).sum(-1)  # (c, a)
        v, i = d2.min(dim=1)
        idx.append(i)
        dist.append(v)
    if not idx:
        return points.new_zeros((0,), dtype=torch.long), points.new_zeros((0,))
    return torch.cat(idx), torch.cat(dist)


@torch.no_grad()
def point_to_node_partition(points: torch.Tensor, nodes: torch.Tensor, k: int) -> Partition:
    """Assign each fine point to its nearest superpoint and keep the K nearest per superpoint.

    Args:
        points: ``(m, 3)`` fine points of one cloud.
        nodes: ``(a, 3)`` superpoints of the same cloud.
        k: patch size K (64 for 3DMatch; 128 for KITTI/ModelNet).

    Returns:
        :class:`Partition` (patch tables ``(a, min(k, largest patch))``). Points assigned beyond
        the K nearest belong to no patch.
    """
    if k < 1:
        raise ValueError(f"point_to_node_partition: k must be >= 1, got {k}")
    m, a = points.shape[0], nodes.shape[0]
    dev = points.device
    if a == 0 or m == 0:
        # one pad column (like the trimmed tables), so an empty cloud does not widen a batch's patches
        return Partition(
            torch.zeros((m,), dtype=torch.long, device=dev),
            torch.zeros((a,), dtype=torch.bool, device=dev),
            torch.full((a, 1), m, dtype=torch.long, device=dev),
            torch.zeros((a, 1), dtype=torch.bool, device=dev),
        )
    p2n, d2 = nearest_node(points, nodes)
    # order points by (node, distance, index): stable sort by distance, then stable sort by node
    o1 = torch.sort(d2, stable=True)[1]
    o2 = torch.sort(p2n[o1], stable=True)[1]
    order = o1[o2]
    node_sorted = p2n[order]
    counts = torch.bincount(p2n, minlength=a)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(m, device=dev) - starts[node_sorted]
    keep = rank < k
    width = min(k, int(counts.max()))  # >= 1: m > 0 points are spread over the nodes
    patch_idx = torch.full((a, width), m, dtype=torch.long, device=dev)
    patch_idx[node_sorted[keep], rank[keep]] = order[keep]
    return Partition(p2n, counts > 0, patch_idx, patch_idx < m)


def gather_rows(table: torch.Tensor, index: torch.Tensor, pad_value: float = 0.0) -> torch.Tensor:
    """``table (m, C)`` gathered at ``index (...)`` with ``index == m`` giving ``pad_value`` rows."""
    padded = torch.cat([table, table.new_full((1, table.shape[1]), pad_value)], 0)
    return index_rows(padded, index)

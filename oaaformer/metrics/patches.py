"""Coarse-level ablation metrics (paper Table 3): Patch Inlier Ratio and Patch Overlap Precision."""

from __future__ import annotations

import numpy as np

from ._checks import as_f64, as_index


def patch_inlier_ratio(coarse_matches, gt_node_corr, gt_node_overlaps=None) -> float:
    """PIR: fraction of the predicted coarse matches Ĉ that belong to the GT set A.

    Args:
        coarse_matches: ``(M, 2) int64`` ``[ref_node, src_node]``.
        gt_node_corr: ``(G, 2) int64`` ``[ref_node, src_node]``, the superpoint pairs of A.
        gt_node_overlaps: optional ``(G,)``; when given, A keeps only pairs with overlap > 0.
    Returns:
        PIR in [0, 1]; no predicted match gives 0.
    """
    f = "patch_inlier_ratio"
    C = as_index(coarse_matches, f, "coarse_matches", (None, 2))
    A = as_index(gt_node_corr, f, "gt_node_corr", (None, 2))
    if gt_node_overlaps is not None:
        ov = as_f64(gt_node_overlaps, f, "gt_node_overlaps", (len(A),))
        A = A[ov > 0]
    if len(C) == 0:
        return 0.0
    if len(A) == 0:
        return 0.0
    # Encode pairs as single int64 keys for a set membership test.
    base = int(max(C[:, 1].max(), A[:, 1].max())) + 1
    hit = np.isin(C[:, 0] * base + C[:, 1], A[:, 0] * base + A[:, 1])
    return float(hit.mean())


def overlap_precision(scores, labels, theta_o: float = 0.5) -> float:
    """Precision of one cloud's predicted-overlap superpoints: ``|{O > θ ∧ ō = 1}| / |{O > θ}|``.

    Args:
        scores: ``(n,)`` ODM scores O in [0, 1].
        labels: ``(n,)`` GT labels ō (bool / {0, 1}, paper Eq. 13).
    Returns:
        precision in [0, 1]; no predicted-overlap superpoint gives 0.
    """
    f = "overlap_precision"
    O = as_f64(scores, f, "scores", (None,))
    y = as_f64(labels, f, "labels", (len(O),)) > 0
    pred = O > theta_o
    if not pred.any():
        return 0.0
    return float(np.mean(y[pred]))


def patch_overlap_precision(ref_scores, ref_labels, src_scores, src_labels, theta_o: float = 0.5) -> float:
    """POP (docs/design.md, Design decisions): :func:`overlap_precision` averaged over the two
    clouds (P and Q) of a pair."""
    return 0.5 * (
        overlap_precision(ref_scores, ref_labels, theta_o) + overlap_precision(src_scores, src_labels, theta_o)
    )


def overlap_labels_from_corr(gt_node_corr, num_ref: int, num_src: int, gt_node_overlaps=None):
    """ODM labels ō from A (paper Eq. 13): a node is 1 when it appears on its side of some pair.

    Returns:
        ``(ref_labels (num_ref,) bool, src_labels (num_src,) bool)``.
    """
    f = "overlap_labels_from_corr"
    A = as_index(gt_node_corr, f, "gt_node_corr", (None, 2))
    if gt_node_overlaps is not None:
        A = A[as_f64(gt_node_overlaps, f, "gt_node_overlaps", (len(A),)) > 0]
    if len(A) and (A[:, 0].max() >= num_ref or A[:, 1].max() >= num_src or A.min() < 0):
        raise ValueError(
            f"{f}: gt_node_corr expected indices within ({num_ref}, {num_src}), "
            f"got max ({A[:, 0].max()}, {A[:, 1].max()})"
        )
    ref = np.zeros(num_ref, dtype=bool)
    src = np.zeros(num_src, dtype=bool)
    ref[A[:, 0]] = True
    src[A[:, 1]] = True
    return ref, src

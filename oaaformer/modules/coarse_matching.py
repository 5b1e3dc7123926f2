"""Superpoint (coarse) matching: the soft matching module (SMM, paper Section 3.2, Eqs. 5-6) and
GeoTransformer's dual-normalised global top-k, with a cap and an empty-set fallback
(docs/design.md, Design decisions). No gradient flows through either.

Matrices are laid out ``[ref, src]``: ``D2[j, i] = |h^Q_j - h^P_i|^2 = 2 - 2 h^Q_j . h^P_i`` for
L2-normalised features. Only superpoints with non-empty patches take part.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .geotransformer.embedding import angle_knn


class CoarseMatches(NamedTuple):
    """``matches (M, 2) int64 [ref_node, src_node]``, ``scores (M,)``, ``fallback``: the SMM produced
    nothing and the top-k fallback was used; ``num_raw``: |C^| before the cap (SMM) or M (top-k)."""

    matches: torch.Tensor
    scores: torch.Tensor
    fallback: bool
    num_raw: int


def _empty(device, dtype) -> CoarseMatches:
    return CoarseMatches(
        torch.zeros((0, 2), dtype=torch.long, device=device), torch.zeros((0,), dtype=dtype, device=device), False, 0
    )


def feature_sqdist(ref_feats: torch.Tensor, src_feats: torch.Tensor) -> torch.Tensor:
    """``(a, d)``, ``(b, d)`` L2-normalised -> ``(a, b)`` squared distances ``max(0, 2 - 2 x.y)``."""
    return torch.clamp(2.0 - 2.0 * (ref_feats @ src_feats.t()), min=0.0)


@torch.no_grad()
def dual_topk_matching(
    ref_feats: torch.Tensor,
    src_feats: torch.Tensor,
    ref_masks: torch.Tensor,
    src_masks: torch.Tensor,
    k: int,
    ref_overlap: torch.Tensor | None = None,
    src_overlap: torch.Tensor | None = None,
    theta_o: float = 0.5,
) -> CoarseMatches:
    """GeoTr matching: ``S = exp(-D2)``, ``S~ = (S / sum_src S) * (S / sum_ref S)``, global top-k.

    With overlap scores given, pairs where either ``O <= theta_o`` are excluded before the top-k
    (``S~ = 0`` there); if that excludes every pair the unfiltered top-k is used
    (``fallback=True``).

    Args:
        ref_feats ``(a, d)``, src_feats ``(b, d)``: L2-normalised features.
        ref_masks ``(a,)``, src_masks ``(b,)``: bool, superpoint has a non-empty patch.
        k: number of matches (256 / 128).

    Returns:
        :class:`CoarseMatches` ordered by decreasing score.
    """
    ri = torch.nonzero(ref_masks, as_tuple=True)[0]
    si = torch.nonzero(src_masks, as_tuple=True)[0]
    if ri.numel() == 0 or si.numel() == 0:
        return _empty(ref_feats.device, ref_feats.dtype)
    s = torch.exp(-feature_sqdist(ref_feats[ri], src_feats[si]))
    s = (s / s.sum(dim=1, keepdim=True)) * (s / s.sum(dim=0, keepdim=True))
    fallback = False
    if ref_overlap is not None and src_overlap is not None:
        keep = (ref_overlap[ri] > theta_o).unsqueeze(1) & (src_overlap[si] > theta_o).unsqueeze(0)
        if bool(keep.any()):
            s = torch.where(keep, s, torch.full_like(s, -1.0))  # excluded pairs sort last
            k = min(k, int(keep.sum()))
        else:
            fallback = True
    k = min(k, s.numel())
    scores, flat = s.reshape(-1).topk(k)
    r, c = flat // s.shape[1], flat % s.shape[1]
    return CoarseMatches(torch.stack([ri[r], si[c]], 1), scores, fallback, k)


@torch.no_grad()
def soft_matching(
    ref_feats: torch.Tensor,
    src_feats: torch.Tensor,
    ref_points: torch.Tensor,
    src_points: torch.Tensor,
    ref_masks: torch.Tensor,
    src_masks: torch.Tensor,
    ref_overlap: torch.Tensor | None = None,
    src_overlap: torch.Tensor | None = None,
    *,
    tau: float = 0.1,
    theta_m: float = 0.05,
    k_s: int = 3,
    theta_o: float = 0.5,
    max_coarse: int = 1024,
    fallback_k: int = 256,
) -> CoarseMatches:
    """Soft matching module (paper Section 3.2, Eqs. 5-6).

    ``S_0 = softmax over ref of -D2/tau`` (per src column), ``S_1 = softmax over src`` (per ref row).
    Source side: for each src i take ``j* = argmax_j S_ij`` and the ``k_s`` spatial neighbours of
    ``j*`` among the valid ref superpoints, keep ``S_0 >= theta_m``; target side symmetric with
    ``S_1``. Union, deduplicated and sorted by (ref, src); then the overlap filter
    (``O^Q_j > theta_o and O^P_i > theta_o``, skipped when no scores are given); score
    ``max(S_0, S_1)``; cap at ``max_coarse`` by score; empty -> :func:`dual_topk_matching`
    (``fallback_k``) on the same features without the overlap filter.

    Args:
        ref_feats ``(a, d)``, src_feats ``(b, d)``: L2-normalised ``H_o``.
        ref_points ``(a, 3)``, src_points ``(b, 3)``: superpoints (each in its own frame).
        ref_masks ``(a,)``, src_masks ``(b,)``: bool, non-empty patch.
        ref_overlap ``(a,)``, src_overlap ``(b,)``: ODM scores or None.

    Returns:
        :class:`CoarseMatches` sorted by (ref, src).
    """
    ri = torch.nonzero(ref_masks, as_tuple=True)[0]
    si = torch.nonzero(src_masks, as_tuple=True)[0]
    if ri.numel() == 0 or si.numel() == 0:
        return _empty(ref_feats.device, ref_feats.dtype)
    na, nb = ri.numel(), si.numel()
    logits = -feature_sqdist(ref_feats[ri], src_feats[si]) / tau  # (na, nb)
    s0 = torch.softmax(logits, dim=0)  # sums to 1 over ref
    s1 = torch.softmax(logits, dim=1)  # sums to 1 over src
    knn_ref = angle_knn(ref_points[ri], k_s)  # (na, k')
    knn_src = angle_knn(src_points[si], k_s)  # (nb, k')
    # source side: candidates {j*} U kNN_Q(j*) for every src column i
    j_star = logits.argmax(dim=0)  # (nb,)
    cand_r = torch.cat([j_star.unsqueeze(1), knn_ref[j_star]], 1)  # (nb, 1+k')
    cand_s = torch.arange(nb, device=ri.device).unsqueeze(1).expand_as(cand_r)
    keep0 = s0[cand_r, cand_s] >= theta_m
    keys0 = cand_r[keep0] * nb + cand_s[keep0]
    # target side: candidates {i*} U kNN_P(i*) for every ref row j
    i_star = logits.argmax(dim=1)  # (na,)
    cand_s1 = torch.cat([i_star.unsqueeze(1), knn_src[i_star]], 1)  # (na, 1+k')
    cand_r1 = torch.arange(na, device=ri.device).unsqueeze(1).expand_as(cand_s1)
    keep1 = s1[cand_r1, cand_s1] >= theta_m
    keys1 = cand_r1[keep1] * nb + cand_s1[keep1]
    keys = torch.unique(torch.cat([keys0, keys1]))  # sorted (ref, src)
    r, c = keys // nb, keys % nb
    if ref_overlap is not None and src_overlap is not None:
        ok = (ref_overlap[ri[r]] > theta_o) & (src_overlap[si[c]] > theta_o)
        r, c = r[ok], c[ok]
    num_raw = int(r.numel())
    if num_raw == 0:
        fb = dual_topk_matching(ref_feats, src_feats, ref_masks, src_masks, fallback_k)
        return CoarseMatches(fb.matches, fb.scores, True, 0)
    scores = torch.maximum(s0[r, c], s1[r, c])
    if num_raw > max_coarse:
        top = torch.sort(scores.topk(max_coarse)[1])[0]  # keep the (ref, src) order
        r, c, scores = r[top], c[top], scores[top]
    return CoarseMatches(torch.stack([ri[r], si[c]], 1), scores, False, num_raw)

"""Exact radius and k-nearest-neighbour search on packed batches (C++ core: a cell grid per cloud,
with the nanoflann kd-tree where the grid does not suit or cannot prove a kNN answer exact)."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from ._convert import array_kind, as_int, as_lengths, as_points, as_real, to_kind
from ._ext_loader import ext
from ._threads import get_num_threads


class KnnResult(NamedTuple):
    indices: Any  # (Nq, k) int64, padded with Ns
    sq_distances: Any  # (Nq, k) float32, padded with +inf


def radius_neighbors(
    queries: Any, supports: Any, query_lengths: Any, support_lengths: Any, radius: float, max_neighbors: int = 0
) -> Any:
    """Supports of the same cloud strictly within ``radius`` of each query.

    A support ``s`` qualifies for query ``q`` when ``d2 < radius**2`` with
    ``d2 = (dx*dx + dy*dy) + dz*dz`` evaluated in float32 (``d = q - s``) and the comparison in
    float64. Row ``i`` lists global indices into the packed ``supports``, by increasing ``d2``,
    ties to the smaller index, padded with ``Ns = len(supports)``. Width
    ``K = min(largest count, max_neighbors)`` if ``max_neighbors > 0`` else the largest count,
    and ``K >= 1``; rows keep their ``K`` nearest. A query of an empty support cloud gets an
    all-``Ns`` row; no queries give shape ``(0, 1)``.

    Args:
        queries: ``(Nq, 3)`` float32/float64 numpy array or CPU tensor, packed.
        supports: ``(Ns, 3)`` float32/float64, packed, same kind as ``queries`` ideally.
        query_lengths: ``(B,)`` int64, ``sum == Nq``.
        support_lengths: ``(B,)`` int64, ``sum == Ns`` (same B).
        radius: finite float > 0.
        max_neighbors: int; ``<= 0`` means no limit.

    Returns:
        ``(Nq, K)`` int64 neighbour indices, numpy or torch like ``queries``.

    Raises:
        TypeError: an input that is neither a numpy array nor a CPU tensor, non-float points,
            non-integer lengths, a radius that is not a number or a max_neighbors that is not an int.
        ValueError: a tensor on another device, wrong shapes, negative lengths or lengths that do
            not sum to the point counts, two batch sizes B, NaN/Inf or ``|x| > 1e18`` coordinates,
            a radius <= 0 or non-finite.
    """
    f = "radius_neighbors"
    kind = array_kind(queries, f, "queries")
    array_kind(supports, f, "supports")
    q = as_points(queries, f, "queries")
    s = as_points(supports, f, "supports")
    ql = as_lengths(query_lengths, f, "query_lengths", total=len(q))
    sl = as_lengths(support_lengths, f, "support_lengths", total=len(s))
    _check_same_batch(f, ql, sl)
    r = as_real(radius, f, "radius")
    m = as_int(max_neighbors, f, "max_neighbors")
    out = ext().radius_neighbors(q, s, ql, sl, r, m, get_num_threads())
    return to_kind(out, kind)


def knn(
    queries: Any, supports: Any, k: int, query_lengths: Any | None = None, support_lengths: Any | None = None
) -> KnnResult:
    """The ``k`` nearest supports of each query (same cloud only when lengths are given).

    Exact search; rows sorted by increasing float32 ``d2 = (dx*dx + dy*dy) + dz*dz``, ties to
    the smaller index. Where a cloud has fewer than ``k`` supports the row is padded with
    ``Ns = len(supports)`` and ``+inf``.

    Args:
        queries: ``(Nq, 3)`` float32/float64 numpy array or CPU tensor, packed.
        supports: ``(Ns, 3)`` float32/float64, packed.
        k: int >= 1.
        query_lengths, support_lengths: ``(B,)`` int64 (both or neither); None = one cloud.

    Returns:
        ``KnnResult(indices (Nq, k) int64, sq_distances (Nq, k) float32)``, numpy or torch like
        ``queries``.

    Raises:
        TypeError: an input that is neither a numpy array nor a CPU tensor, non-float points,
            non-integer lengths or a k that is not an int.
        ValueError: a tensor on another device, wrong shapes, only one of the two lengths given,
            negative lengths or lengths that do not sum to the point counts, two batch sizes B,
            NaN/Inf or ``|x| > 1e18`` coordinates, k < 1.
    """
    f = "knn"
    kind = array_kind(queries, f, "queries")
    array_kind(supports, f, "supports")
    q = as_points(queries, f, "queries")
    s = as_points(supports, f, "supports")
    kk = as_int(k, f, "k", minimum=1)
    if (query_lengths is None) != (support_lengths is None):
        raise ValueError(
            f"{f}: query_lengths and support_lengths must be given together, got "
            f"only {'query_lengths' if support_lengths is None else 'support_lengths'}"
        )
    if query_lengths is None:
        ql = np.array([len(q)], dtype=np.int64)
        sl = np.array([len(s)], dtype=np.int64)
    else:
        ql = as_lengths(query_lengths, f, "query_lengths", total=len(q))
        sl = as_lengths(support_lengths, f, "support_lengths", total=len(s))
        _check_same_batch(f, ql, sl)
    idx, d2 = ext().knn(q, s, ql, sl, kk, get_num_threads())
    return to_kind(KnnResult(idx, d2), kind)


def _check_same_batch(f: str, ql: np.ndarray, sl: np.ndarray) -> None:
    if len(ql) != len(sl):
        raise ValueError(
            f"{f}: query_lengths and support_lengths must have the same length B, got {len(ql)} and {len(sl)}"
        )

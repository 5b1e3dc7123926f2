"""Brute-force numpy oracles for the C++ ops (tests only; O(N^2) memory per cloud).

They implement the documented semantics independently of the C++ code: the official
GeoTransformer grid in float32 (origin ``floor(min * float(1 / v)) * v``, voxel index
``floor((p - origin) / v)``, float32 sums in input order) with ``np.unique`` ordering; neighbour distances
``d2 = (dx*dx + dy*dy) + dz*dz`` in float32, radius test ``float64(d2) < r*r``, order by
``(d2, index)`` via ``np.lexsort``.
"""

from __future__ import annotations

import numpy as np


def grid_subsample_ref(points: np.ndarray, lengths: np.ndarray, voxel_size: float):
    """``(N,3)``, ``(B,)`` -> ``((M,3) float32, (B,) int64)``, ascending voxel index per cloud.

    The official grid_subsampling_cpu.cpp in numpy float32 (numpy's float32 operations round
    as its C++ ones do): ``v = float32(voxel_size)``; per axis ``origin = floor(min *
    float32(1 / v)) * v``, index ``floor((p - origin) / v)``, ``nX, nY`` the indices of the
    maximum + 1. An index of -1 (the origin an ulp above the minimum) is decoded as its linear
    key ``iX + nX iY + nX nY iZ`` decodes: a borrow from the next axis. Barycentre: float32 sums
    in input order (``np.add.at`` is unbuffered) times ``float32(1 / count)``.
    """
    points = np.asarray(points, dtype=np.float32)
    v = np.float32(voxel_size)
    inv = np.float32(1.0 / np.float64(v))
    out, out_len, start = [], [], 0
    for n in np.asarray(lengths, dtype=np.int64):
        p = points[start : start + n]
        start += n
        if n == 0:
            out_len.append(0)
            continue
        origin = np.floor(p.min(0) * inv) * v
        idx = np.floor((p - origin) / v).astype(np.int64)
        size = np.floor((p.max(0) - origin) / v).astype(np.int64) + 1
        lin = idx[:, 0] + size[0] * (idx[:, 1] + size[1] * idx[:, 2])  # exact: small test clouds
        keys = np.stack([lin % size[0], (lin // size[0]) % size[1], lin // (size[0] * size[1])], 1)
        uniq, inv_idx = np.unique(keys, axis=0, return_inverse=True)
        inv_idx = inv_idx.reshape(-1)
        sums = np.zeros((len(uniq), 3), np.float32)
        np.add.at(sums, inv_idx, p)  # unbuffered, in input order, float32
        cnt = np.bincount(inv_idx, minlength=len(uniq)).astype(np.float64)
        out.append(sums * (1.0 / cnt).astype(np.float32)[:, None])
        out_len.append(len(uniq))
    pts = np.concatenate(out) if out else np.zeros((0, 3), np.float32)
    return pts.reshape(-1, 3), np.array(out_len, dtype=np.int64)


def _sq_dist(q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``(nq,3)``, ``(ns,3)`` float32 -> ``(nq, ns)`` float32 ``(dx*dx + dy*dy) + dz*dz``."""
    d = q[:, None, :] - s[None, :, :]
    return (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + d[..., 2] * d[..., 2]


def _sorted_rows(d2: np.ndarray, mask: np.ndarray):
    """Per row: column indices with mask, ordered by (d2, index)."""
    rows = []
    for i in range(d2.shape[0]):
        cols = np.nonzero(mask[i])[0]
        rows.append(cols[np.lexsort((cols, d2[i, cols]))])
    return rows


def _offsets(lengths) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(np.asarray(lengths, dtype=np.int64))])


def radius_neighbors_ref(queries, supports, query_lengths, support_lengths, radius, max_neighbors=0) -> np.ndarray:
    """``(Nq, K)`` int64, padded with ``Ns``; see ``oaaformer.ops.radius_neighbors``."""
    q = np.asarray(queries, dtype=np.float32)
    s = np.asarray(supports, dtype=np.float32)
    qo, so = _offsets(query_lengths), _offsets(support_lengths)
    rows = [None] * len(q)
    for b in range(len(qo) - 1):
        qb, sb = q[qo[b] : qo[b + 1]], s[so[b] : so[b + 1]]
        d2 = _sq_dist(qb, sb)
        mask = d2.astype(np.float64) < float(radius) * float(radius)
        for i, cols in enumerate(_sorted_rows(d2, mask)):
            rows[qo[b] + i] = cols + so[b]
    found = max([len(r) for r in rows], default=0)
    k = min(found, max_neighbors) if max_neighbors > 0 else found
    k = max(k, 1)
    out = np.full((len(q), k), len(s), dtype=np.int64)
    for i, r in enumerate(rows):
        r = r[:k]
        out[i, : len(r)] = r
    return out


def knn_ref(queries, supports, k, query_lengths=None, support_lengths=None):
    """``((Nq, k) int64 padded Ns, (Nq, k) float32 padded inf)``; see ``oaaformer.ops.knn``."""
    q = np.asarray(queries, dtype=np.float32)
    s = np.asarray(supports, dtype=np.float32)
    if query_lengths is None:
        query_lengths, support_lengths = [len(q)], [len(s)]
    qo, so = _offsets(query_lengths), _offsets(support_lengths)
    idx = np.full((len(q), k), len(s), dtype=np.int64)
    dist = np.full((len(q), k), np.inf, dtype=np.float32)
    for b in range(len(qo) - 1):
        qb, sb = q[qo[b] : qo[b + 1]], s[so[b] : so[b + 1]]
        d2 = _sq_dist(qb, sb)
        for i, cols in enumerate(_sorted_rows(d2, np.ones_like(d2, dtype=bool))):
            cols = cols[:k]
            idx[qo[b] + i, : len(cols)] = cols + so[b]
            dist[qo[b] + i, : len(cols)] = d2[i, cols]
    return idx, dist

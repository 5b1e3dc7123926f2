"""Independent references for the data tests (numpy / scipy, float64 where it matters)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def offsets(lengths):
    lengths = np.asarray(lengths, np.int64)
    return np.concatenate([[0], np.cumsum(lengths)])


def brute_grid_subsample(points, lengths, voxel):
    """Per cloud, the barycentre of each occupied voxel of the official GeoTransformer grid (its
    float32 arithmetic: ``oaaformer.ops._reference.grid_subsample_ref``, the numpy oracle the
    op itself is tested against; ``floor(p / v)`` in float64 would put points lying on a voxel
    face, common in quantised fragments, in other voxels); rows sorted lexicographically by
    coordinate (order-free comparison)."""
    from oaaformer.ops._reference import grid_subsample_ref

    pts, lens = grid_subsample_ref(np.asarray(points, np.float32), np.asarray(lengths, np.int64), voxel)
    return sort_rows_per_cloud(pts, lens), lens


def sort_rows_per_cloud(points, lengths):
    o = offsets(lengths)
    parts = [points[o[b] : o[b + 1]] for b in range(len(lengths))]
    return np.concatenate([p[np.lexsort(p.T[::-1])] for p in parts]) if parts else points


def brute_radius(queries, supports, q_lengths, s_lengths, radius, limit, rows_subset=None):
    """Reference neighbour lists: same cloud, ``d2 < r^2``, sorted by (d2, index), truncated to
    ``limit`` (<= 0: none), width ``max(1, min(max count, limit))``, padded with ``Ns``.
    Candidates come from a scipy kd-tree with a slightly larger radius, then the exact test on
    the float32 squared distance. ``rows_subset`` (sorted query indices) returns only those rows;
    the width is then exact only when some subset row reaches ``limit`` (else all rows are used)."""
    if rows_subset is not None:
        q_all = np.asarray(queries, np.float32)
        qo = offsets(q_lengths)
        sub_len = np.diff(np.searchsorted(rows_subset, qo))
        out = brute_radius(q_all[rows_subset], supports, sub_len, s_lengths, radius, limit)
        if limit > 0 and out.shape[1] == limit and (out[:, -1] < len(supports)).any():
            return out
        full = brute_radius(queries, supports, q_lengths, s_lengths, radius, limit)
        return full[rows_subset]
    queries = np.asarray(queries, np.float32)
    supports = np.asarray(supports, np.float32)
    ns, nq = len(supports), len(queries)
    qo, so = offsets(q_lengths), offsets(s_lengths)
    rows, cols = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for b in range(len(q_lengths)):
        q = queries[qo[b] : qo[b + 1]]
        s = supports[so[b] : so[b + 1]]
        if len(s) == 0 or len(q) == 0:
            continue
        cand = cKDTree(s.astype(np.float64)).query_ball_point(q.astype(np.float64), radius * (1 + 1e-4) + 1e-7)
        counts = np.fromiter((len(c) for c in cand), np.int64, len(cand))
        rows.append(np.repeat(np.arange(len(q)), counts) + qo[b])
        cols.append(np.fromiter((j for c in cand for j in c), np.int64, counts.sum()) + so[b])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    d = queries[rows] - supports[cols]
    d2 = ((d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2]).astype(np.float64)
    keep = d2 < radius * radius
    rows, cols, d2 = rows[keep], cols[keep], d2[keep]
    order = np.lexsort((cols, d2, rows))
    rows, cols = rows[order], cols[order]
    counts = np.bincount(rows, minlength=nq)
    rank = np.arange(len(rows)) - np.repeat(offsets(counts)[:-1], counts)
    width = int(counts.max()) if nq and len(rows) else 0
    if limit > 0:
        width = min(width, limit)
    width = max(width, 1)
    out = np.full((nq, width), ns, np.int64)
    sel = rank < width
    out[rows[sel], rank[sel]] = cols[sel]
    return out


def random_clouds(rng, sizes, extent=1.0):
    pts = [rng.uniform(-extent, extent, (n, 3)).astype(np.float32) for n in sizes]
    return np.concatenate(pts) if pts else np.zeros((0, 3), np.float32), np.asarray(sizes, np.int64)


def assert_proper_rigid(t: np.ndarray) -> None:
    """``t`` is a (4, 4) float64 proper rigid transform (orthonormal, det +1, last row 0 0 0 1)."""
    assert t.shape == (4, 4) and t.dtype == np.float64
    r = t[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
    assert abs(np.linalg.det(r) - 1.0) < 1e-9
    np.testing.assert_array_equal(t[3], [0, 0, 0, 1])

"""Multi-level input preparation (GeoTransformer's ``precompute_data_stack_mode``).

Level ``l`` (0-based) has voxel ``v * 2**l`` and radius ``r_l = r * 2**l``. Level 0 is the input
points (grid-subsampled at ``v`` only when ``subsample_first_level``); level ``l >= 1`` is
``grid_subsample(level l-1, v * 2**l)``. Per level:

* ``neighbors[l]   = radius_neighbors(pts[l],   pts[l],   r_l,   limit_l)``     ``(n_l, H)``
* ``subsampling[l] = radius_neighbors(pts[l+1], pts[l],   r_l,   limit_l)``     ``(n_{l+1}, H)``
* ``upsampling[l]  = radius_neighbors(pts[l],   pts[l+1], 2 r_l, limit_{l+1})`` ``(n_l, H)``

Indices are global into the stacked support points of that call, padded with the support count.

The KPConv decoder reads only the nearest coarse point (column 0) of ``upsampling[l]``, and only
for the levels it decodes to (``l >= fine_level - 1``). ``decoder_levels`` builds just that:
one column for those levels and ``(n_l, 0)`` arrays for the others, the same numbers for the
model (the official layout, with every level and column, is the default).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["build_pyramid", "histogram_bound", "default_neighbor_limits"]


def histogram_bound(voxel_size: float, radius: float) -> int:
    """Upper bound on the neighbour count of a grid-subsampled cloud, ``ceil(4/3 pi (r/v + 1)^3)``
    (180 for 3DMatch/ModelNet, 607 for KITTI); the calibration histogram length."""
    return int(math.ceil(4.0 / 3.0 * math.pi * (radius / voxel_size + 1.0) ** 3))


def default_neighbor_limits(num_stages: int, voxel_size: float, radius: float) -> list[int]:
    """Limits used when none are configured or calibrated: the histogram bound at every level,
    i.e. no truncation of any neighbourhood a grid-subsampled cloud can have."""
    return [histogram_bound(voxel_size, radius)] * int(num_stages)


def _check_positive(name: str, value) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"build_pyramid: {name} expected a positive number, got {value!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"build_pyramid: {name} expected a positive finite number, got {value!r}")
    return value


def build_pyramid(
    points: np.ndarray,
    lengths: np.ndarray,
    num_stages: int,
    voxel_size: float,
    radius: float,
    neighbor_limits: Sequence[int] | None = None,
    subsample_first_level: bool = False,
    decoder_levels: Sequence[int] | None = None,
) -> dict[str, list[np.ndarray]]:
    """Subsampling pyramid and neighbour indices for a stacked batch.

    Args:
        points: ``(N, 3) float32`` stacked clouds (numpy; float64 is converted).
        lengths: ``(C,) int64`` points per cloud, summing to N.
        num_stages: L >= 1 levels.
        voxel_size: v, the level-0 voxel (level l uses ``v * 2**l``).
        radius: r, the level-0 neighbourhood radius (level l uses ``r * 2**l``).
        neighbor_limits: L ints, the maximum neighbours kept per level (<= 0 means unlimited);
            None uses :func:`default_neighbor_limits`.
        subsample_first_level: grid-subsample the input at ``v`` for level 0.
        decoder_levels: the levels ``l`` whose ``upsampling[l]`` a decoder reads, nearest point
            only: those get ``(n_l, 1)``, the others ``(n_l, 0)``; None: every level in full.

    Returns:
        dict with ``points`` (L x ``(n_l, 3) float32``), ``lengths`` (L x ``(C,) int64``),
        ``neighbors`` (L x ``(n_l, H_l) int64``), ``subsampling`` (L-1 x ``(n_{l+1}, H_l) int64``),
        ``upsampling`` (L-1 x ``(n_l, H_{l+1}) int64``), all numpy.
    """
    from oaaformer.ops import grid_subsample, radius_neighbors

    if isinstance(num_stages, bool) or not isinstance(num_stages, (int, np.integer)) or num_stages < 1:
        raise ValueError(f"build_pyramid: num_stages expected an int >= 1, got {num_stages!r}")
    num_stages = int(num_stages)
    voxel_size = _check_positive("voxel_size", voxel_size)
    radius = _check_positive("radius", radius)
    if neighbor_limits is None:
        neighbor_limits = default_neighbor_limits(num_stages, voxel_size, radius)
    neighbor_limits = [int(x) for x in neighbor_limits]
    if len(neighbor_limits) != num_stages:
        raise ValueError(
            f"build_pyramid: neighbor_limits expected {num_stages} entries (one per level), "
            f"got {len(neighbor_limits)}: {neighbor_limits}"
        )
    points = np.ascontiguousarray(np.asarray(points), dtype=np.float32)
    lengths = np.ascontiguousarray(np.asarray(lengths), dtype=np.int64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"build_pyramid: points expected shape (N, 3), got {points.shape}")
    if lengths.ndim != 1 or (lengths < 0).any() or int(lengths.sum()) != len(points):
        raise ValueError(
            f"build_pyramid: lengths expected (C,) non-negative ints summing to {len(points)}, got {lengths.tolist()}"
        )

    pts, lens = [], []
    cur, cur_len = points, lengths
    for level in range(num_stages):
        if level > 0 or subsample_first_level:
            cur, cur_len = grid_subsample(cur, cur_len, voxel_size * 2**level)
            cur = np.ascontiguousarray(cur, dtype=np.float32)
            cur_len = np.ascontiguousarray(cur_len, dtype=np.int64)
        pts.append(cur)
        lens.append(cur_len)

    neighbors, subsampling, upsampling = [], [], []
    for level in range(num_stages):
        r = radius * 2**level
        neighbors.append(radius_neighbors(pts[level], pts[level], lens[level], lens[level], r, neighbor_limits[level]))
        if level < num_stages - 1:
            subsampling.append(
                radius_neighbors(pts[level + 1], pts[level], lens[level + 1], lens[level], r, neighbor_limits[level])
            )
            if decoder_levels is None:
                limit = neighbor_limits[level + 1]
            elif level in decoder_levels:
                limit = 1  # the nearest, as column 0 of the full list (both ordered by distance, then index)
            else:
                upsampling.append(np.empty((len(pts[level]), 0), np.int64))
                continue
            upsampling.append(radius_neighbors(pts[level], pts[level + 1], lens[level], lens[level + 1], 2 * r, limit))
    return dict(points=pts, lengths=lens, neighbors=neighbors, subsampling=subsampling, upsampling=upsampling)

"""Voxel-grid subsampling of packed point-cloud batches (C++ core)."""

from __future__ import annotations

from typing import Any, NamedTuple

from ._convert import array_kind, as_lengths, as_points, as_real, to_kind
from ._ext_loader import ext
from ._threads import get_num_threads


class GridSubsampleResult(NamedTuple):
    points: Any  # (M, 3) float32 barycentres
    lengths: Any  # (B,) int64 voxels per cloud


def grid_subsample(points: Any, lengths: Any, voxel_size: float) -> GridSubsampleResult:
    """One barycentre per occupied voxel, per cloud of a packed batch.

    The official GeoTransformer (KPConv) grid subsampling, its float32 arithmetic reproduced bit
    for bit (the same points as its extension): with ``v = float32(voxel_size)`` and, per cloud
    and axis, ``origin = floor(min * float32(1 / v)) * v``, a point's voxel index is
    ``floor((p - origin) / v)``, all in float32. Voxel faces are at multiples of ``v`` (the origin
    is one), and a point lying on a face goes to the side its float32 rounding picks. Where the
    origin rounds an ulp above the minimum, the minimum's index is -1 and the point joins the
    voxel the official linear key ``iX + nX iY + nX nY iZ`` names (``(nX - 1, iY - 1, iZ)``).
    Each output point is the float32 sum of its voxel's points, in input order, times
    ``float32(1 / count)``.
    Output order: clouds in input order; within a cloud, the official order, that of its
    ``std::unordered_map`` keyed by ``iX + nX iY + nX nY iZ`` with the voxels inserted at their
    first point (libstdc++'s; deterministic). The next level of a pyramid sums its voxels' points
    in this order, in float32, so it takes the official order for the official points there too.
    (A cloud spanning more than 2^64 voxels, where the official key can wrap and merge voxels,
    keeps its voxels apart, in ascending ``(i, j, k)`` order.) An empty cloud gives
    ``lengths[b] == 0``.

    Args:
        points: ``(N, 3)`` float32/float64 numpy array or CPU tensor, packed clouds.
        lengths: ``(B,)`` int64 (array, tensor or list), ``sum == N``.
        voxel_size: finite float > 0, same unit as ``points``.

    Returns:
        ``GridSubsampleResult(points (M, 3) float32, lengths (B,) int64)``, numpy or torch like
        ``points``.

    Raises:
        TypeError: non-array input, non-float points, non-integer lengths, non-number voxel_size.
        ValueError: wrong shapes, negative lengths or a sum != N, NaN/Inf coordinates,
            voxel_size <= 0, non-finite or outside the float32 range, or a voxel index
            ``(p - origin) / v`` that is not finite or >= 2^62 in float32.
    """
    f = "grid_subsample"
    kind = array_kind(points, f, "points")
    pts = as_points(points, f, "points")
    lens = as_lengths(lengths, f, "lengths", total=len(pts))
    v = as_real(voxel_size, f, "voxel_size")
    out_pts, out_lens = ext().grid_subsample(pts, lens, v, get_num_threads())
    return to_kind(GridSubsampleResult(out_pts, out_lens), kind)

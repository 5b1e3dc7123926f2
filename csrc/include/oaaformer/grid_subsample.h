// Voxel-grid subsampling of a packed batch of point clouds (KPConv convention).
#pragma once
#include <vector>

#include "oaaformer/types.h"

namespace oaaformer {

struct GridSubsampleResult {
  std::vector<float> points;   // (M, 3) row-major barycentres
  std::vector<Index> lengths;  // (B,) points per output cloud
};

// One barycentre per occupied voxel, per cloud: the official GeoTransformer / KPConv grid
// subsampling (grid_subsampling_cpu.cpp), its float32 arithmetic reproduced bit for bit. With v =
// float(voxel_size) and per axis the cloud's minimum `min`: origin o = floor(min * float(1 / v)) *
// v and voxel index i = floor((p - o) / v), all in float32 (so a point lying on a voxel face goes
// to the side its rounding picks, as in the official code). A point whose index rounds to -1 (o an
// ulp above the minimum) joins the voxel its official linear key iX + nX * iY + nX * nY * iZ wraps
// to (nX, nY: the indices of the maximum + 1). The barycentre is the float32 sum of the voxel's
// points in input order times float(1.0 / count).
// Output order: the official's, within each cloud: the iteration order of its
// std::unordered_map<size_t, ...> keyed by the linear key (mod 2^64), the voxels inserted in the
// order of their first point (identical to the official extension built against the same C++
// standard library; deterministic). It matters beyond the level: the next level sums its voxels'
// points in this order, in float32. Clouds in input order; an empty cloud gives lengths[b] = 0.
// Deliberate difference: where two voxels share an official key (a cloud spanning more than
// 2^64 voxels), the official merges them; ours keeps them apart and lists that cloud's voxels in
// ascending (i, j, k) order.
// Results are identical for every num_threads (<= 0: all hardware threads).
// Throws std::invalid_argument on non-finite coordinates, bad lengths, voxel_size <= 0,
// non-finite or outside the float32 range, or a voxel index that is not finite or does not fit
// in int64 (|(p - o) / v| >= 2^62).
GridSubsampleResult grid_subsample(PointsView points, LengthsView lengths, double voxel_size,
                                   int num_threads);

}  // namespace oaaformer

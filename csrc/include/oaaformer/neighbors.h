// Exact neighbour search on packed batches: one search index per support cloud, built once and
// shared by its queries; a query of cloud b only sees the supports of cloud b. The index is a
// nanoflann kd-tree (leaf size 10) or, for radius search, a dense grid of radius-sized cells
// when the cloud suits it (results are identical; only the speed differs).
//
// Distances: d2 = (dx*dx + dy*dy) + dz*dz evaluated in float32 with d = q - s, the value
// returned by knn. Order: increasing d2, ties broken by the smaller support index. Indices are
// global row indices into the packed supports; missing entries are padded with Ns (= rows of
// supports) and, for knn, +inf. Every kernel parallelises over queries (OpenMP); each query is
// computed independently, so results are identical for every num_threads (<= 0: all threads).
#pragma once
#include <vector>

#include "oaaformer/types.h"

namespace oaaformer {

// Search structure (results never depend on it). radius_neighbors, kAuto: a grid of
// radius-sized cells when the key range is small and cells hold few points on average, else the
// kd-tree. knn, kAuto/kGrid: a grid with density-chosen cells, answering each query from its
// 27-cell block only when no point outside can be nearer, else from the kd-tree. kTree forces
// the kd-tree; kGrid forces the grid for radius search (falls back when it cannot be built).
enum class SearchMethod { kAuto = 0, kTree = 1, kGrid = 2 };

struct NeighborsResult {
  std::vector<Index> indices;  // (rows, cols) row-major
  Index rows = 0;
  Index cols = 0;
};

// Supports strictly within radius: (double)d2 < radius * radius. Width K = min(largest count,
// max_neighbors) when max_neighbors > 0, else the largest count; K >= 1. Rows keep their K
// nearest. Throws std::invalid_argument on bad input (non-finite points, bad lengths, batch
// mismatch, radius <= 0 or non-finite).
NeighborsResult radius_neighbors(PointsView queries, PointsView supports, LengthsView query_lengths,
                                 LengthsView support_lengths, double radius, Index max_neighbors,
                                 int num_threads, SearchMethod method = SearchMethod::kAuto);

// The k nearest supports of each query. Writes (queries.rows, k) entries to out_indices and
// out_sq_distances (caller-allocated). Throws std::invalid_argument on bad input or k < 1.
void knn(PointsView queries, PointsView supports, LengthsView query_lengths,
         LengthsView support_lengths, Index k, int num_threads, Index* out_indices,
         float* out_sq_distances, SearchMethod method = SearchMethod::kAuto);

}  // namespace oaaformer

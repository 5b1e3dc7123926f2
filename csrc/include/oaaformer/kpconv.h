// Rigid KPConv neighbour aggregation for CPU inference: the influence-weighted sums
// of the neighbour features, with the influences computed on the fly (never stored).
#pragma once
#include <cstdint>

#include "oaaformer/types.h"

namespace oaaformer {

// For every query q (rows of `q_points`, (nq, 3)) and kernel point x_k ((k, 3)):
//   out[q, k, :] = sum_h max(0, 1 - |s[j] - q - x_k| / sigma) * feats[j, :],  j = neighbors[q, h]
// over the neighbour list ((nq, h) int64, padded with ns: pads are skipped); and
//   count[q] = max(1, #{h : j < ns and feat_sums[j] > 0})   (the reference's normalisation).
// `s_points` (ns, 3), `feats` (ns, c) and `feat_sums` (ns,) are row-major. Every query is
// independent, so results do not depend on `num_threads` (<= 0: all hardware threads).
// Throws std::invalid_argument for a neighbour index outside [0, ns].
template <class T>
void kpconv_aggregate(const T* q_points, Index nq, const T* s_points, const T* feats,
                      const T* feat_sums, Index ns, Index c, const Index* neighbors, Index h,
                      const T* kernel_points, Index k, double sigma, T* out, Index* count,
                      int num_threads);

// Max-pooling over neighbour lists: out[q, :] = max_h row(neighbors[q, h]) where a pad (index ns)
// is a zero row that takes part in the max (the reference's shadow row); NaN propagates as in
// torch.max. `feats` (ns, c), `neighbors` (nq, h) int64, `out` (nq, c). h == 0 gives zeros.
template <class T>
void neighbor_max(const T* feats, Index ns, Index c, const Index* neighbors, Index nq, Index h,
                  T* out, int num_threads);

// Interpolated geometric structure embedding (oaaformer/modules/geotransformer/embedding.py, table
// path) for inference: out[n, :] = lerp(t_d, rho[n] * inv_d) + red_m lerp(t_a, alpha[n, m] * inv_a)
// with red = max (reduction 0) or mean (1) over the k angle neighbours; lerp(t, x) at
// x clamped to [0, G-1], left row min(floor(x), G-2). t_d (g_d, d), t_a (g_a, d), alpha (n, k),
// out (n, d), row-major; g_d, g_a >= 2.
template <class T>
void embedding_table_lookup(const T* rho, const T* alpha, Index n, Index k, const T* t_d, Index g_d,
                            const T* t_a, Index g_a, Index d, double inv_d, double inv_a,
                            int reduction, T* out, int num_threads);

}  // namespace oaaformer

#include "oaaformer/kpconv.h"

#include <cmath>
#include <stdexcept>
#include <string>
#include <vector>

#include "oaaformer/parallel.h"

namespace oaaformer {

namespace {
void check_neighbors(const Index* neighbors, Index size, Index ns, const char* func) {
  for (Index i = 0; i < size; ++i) {
    if (neighbors[i] < 0 || neighbors[i] > ns) {
      throw std::invalid_argument(std::string(func) + ": neighbour index " +
                                  std::to_string(neighbors[i]) + " outside [0, " +
                                  std::to_string(ns) + "]");
    }
  }
}
}  // namespace

template <class T>
void kpconv_aggregate(const T* q_points, Index nq, const T* s_points, const T* feats,
                      const T* feat_sums, Index ns, Index c, const Index* neighbors, Index h,
                      const T* kernel_points, Index k, double sigma, T* out, Index* count,
                      int num_threads) {
  if (!(sigma > 0)) throw std::invalid_argument("kpconv_aggregate: sigma must be positive");
  check_neighbors(neighbors, nq * h, ns, "kpconv_aggregate");
  const int threads = resolve_threads(num_threads);
  const T inv_sigma = static_cast<T>(1.0 / sigma);
  // a kernel point farther than sigma has no influence: the squared distances of one neighbour
  // to all kernel points are one vectorisable loop, and only the few within reach take a sqrt.
  // The bound has a margin over sigma^2 so that every point with w > 0 passes it (w itself is
  // computed exactly as before, so the sums are bit for bit the same).
  const T reach2 = static_cast<T>(sigma * sigma * (1.0 + 1e-3));
  std::vector<T> kx(k), ky(k), kz(k);
  for (Index b = 0; b < k; ++b) {
    kx[b] = kernel_points[3 * b];
    ky[b] = kernel_points[3 * b + 1];
    kz[b] = kernel_points[3 * b + 2];
  }
#ifdef OAAFORMER_HAVE_OPENMP
#pragma omp parallel num_threads(threads) if (threads > 1)
#endif
  {
    std::vector<T> d2(k);
#ifdef OAAFORMER_HAVE_OPENMP
#pragma omp for schedule(static)
#endif
    for (Index q = 0; q < nq; ++q) {
      T* acc = out + q * k * c;
      for (Index i = 0; i < k * c; ++i) acc[i] = T(0);
      const T qx = q_points[3 * q], qy = q_points[3 * q + 1], qz = q_points[3 * q + 2];
      Index n_valid = 0;
      for (Index a = 0; a < h; ++a) {
        const Index j = neighbors[q * h + a];
        if (j == ns) continue;  // pad (the zero shadow row)
        if (feat_sums[j] > T(0)) ++n_valid;
        const T yx = s_points[3 * j] - qx, yy = s_points[3 * j + 1] - qy,
                yz = s_points[3 * j + 2] - qz;
        const T* f = feats + j * c;
        for (Index b = 0; b < k; ++b) {
          const T dx = yx - kx[b], dy = yy - ky[b], dz = yz - kz[b];
          d2[b] = dx * dx + dy * dy + dz * dz;
        }
        for (Index b = 0; b < k; ++b) {
          if (!(d2[b] < reach2)) continue;  // also skips NaN, as w > 0 below does
          const T w = T(1) - std::sqrt(d2[b]) * inv_sigma;
          if (!(w > T(0))) continue;
          T* row = acc + b * c;
#ifdef OAAFORMER_HAVE_OPENMP
#pragma omp simd
#endif
          for (Index e = 0; e < c; ++e) row[e] += w * f[e];
        }
      }
      count[q] = n_valid > 0 ? n_valid : 1;
    }
  }
}

template <class T>
void neighbor_max(const T* feats, Index ns, Index c, const Index* neighbors, Index nq, Index h,
                  T* out, int num_threads) {
  check_neighbors(neighbors, nq * h, ns, "neighbor_max");
  const int threads = resolve_threads(num_threads);
#ifdef OAAFORMER_HAVE_OPENMP
#pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
#endif
  for (Index q = 0; q < nq; ++q) {
    T* row = out + q * c;
    const Index* nb = neighbors + q * h;
    bool has_pad = h == 0;
    Index first = -1;
    for (Index a = 0; a < h; ++a) {
      if (nb[a] == ns)
        has_pad = true;
      else if (first < 0)
        first = nb[a];
    }
    if (first < 0) {  // only pads (or no neighbour): the zero row
      for (Index e = 0; e < c; ++e) row[e] = T(0);
      continue;
    }
    const T* f0 = feats + first * c;
    for (Index e = 0; e < c; ++e) row[e] = f0[e];
    for (Index a = 0; a < h; ++a) {
      const Index j = nb[a];
      if (j == ns || j == first) continue;
      const T* f = feats + j * c;
      for (Index e = 0; e < c; ++e) {
        const T v = f[e];
        row[e] = (v > row[e] || v != v) ? v : row[e];
      }
    }
    if (has_pad) {
      for (Index e = 0; e < c; ++e) row[e] = (T(0) > row[e]) ? T(0) : row[e];
    }
  }
}

template <class T>
void embedding_table_lookup(const T* rho, const T* alpha, Index n, Index k, const T* t_d, Index g_d,
                            const T* t_a, Index g_a, Index d, double inv_d, double inv_a,
                            int reduction, T* out, int num_threads) {
  if (g_d < 2 || g_a < 2)
    throw std::invalid_argument("embedding_table_lookup: tables need >= 2 rows");
  if (reduction != 0 && reduction != 1)
    throw std::invalid_argument("embedding_table_lookup: reduction 0 or 1");
  const int threads = resolve_threads(num_threads);
  const T id = static_cast<T>(inv_d), ia = static_cast<T>(inv_a);
  auto bin = [](T u, T inv, Index g, Index& left) {
    T x = u * inv;
    x = x < T(0) ? T(0) : (x > T(g - 1) ? T(g - 1) : x);
    left = static_cast<Index>(std::floor(x));
    if (left > g - 2) left = g - 2;
    return x - static_cast<T>(left);
  };
  const T inv_k = k > 0 ? T(1) / static_cast<T>(k) : T(0);
#ifdef OAAFORMER_HAVE_OPENMP
#pragma omp parallel for schedule(static) num_threads(threads) if (threads > 1)
#endif
  for (Index i = 0; i < n; ++i) {
    T* row = out + i * d;
    if (k > 0) {
      for (Index m = 0; m < k; ++m) {
        Index left;
        const T f = bin(alpha[i * k + m], ia, g_a, left);
        const T* a0 = t_a + left * d;
        const T* a1 = a0 + d;
        if (m == 0) {
          for (Index c = 0; c < d; ++c) row[c] = a0[c] + f * (a1[c] - a0[c]);
        } else if (reduction == 0) {
          for (Index c = 0; c < d; ++c) {
            const T v = a0[c] + f * (a1[c] - a0[c]);
            row[c] = (v > row[c] || v != v) ? v : row[c];
          }
        } else {
          for (Index c = 0; c < d; ++c) row[c] += a0[c] + f * (a1[c] - a0[c]);
        }
      }
      if (reduction == 1) {
        for (Index c = 0; c < d; ++c) row[c] *= inv_k;
      }
    } else {
      for (Index c = 0; c < d; ++c) row[c] = T(0);
    }
    Index left;
    const T f = bin(rho[i], id, g_d, left);
    const T* d0 = t_d + left * d;
    const T* d1 = d0 + d;
    for (Index c = 0; c < d; ++c) row[c] += d0[c] + f * (d1[c] - d0[c]);
  }
}

template void embedding_table_lookup<float>(const float*, const float*, Index, Index, const float*,
                                            Index, const float*, Index, Index, double, double, int,
                                            float*, int);
template void embedding_table_lookup<double>(const double*, const double*, Index, Index,
                                             const double*, Index, const double*, Index, Index,
                                             double, double, int, double*, int);

template void neighbor_max<float>(const float*, Index, Index, const Index*, Index, Index, float*,
                                  int);
template void neighbor_max<double>(const double*, Index, Index, const Index*, Index, Index, double*,
                                   int);

template void kpconv_aggregate<float>(const float*, Index, const float*, const float*, const float*,
                                      Index, Index, const Index*, Index, const float*, Index,
                                      double, float*, Index*, int);
template void kpconv_aggregate<double>(const double*, Index, const double*, const double*,
                                       const double*, Index, Index, const Index*, Index,
                                       const double*, Index, double, double*, Index*, int);

}  // namespace oaaformer

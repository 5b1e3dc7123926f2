// FSR (paper Section 3.4). Deviations from the paper's text, each an option (fsr.h; the
// decisions behind the defaults: docs/design.md, Design decisions):
//  * Spectral step for N > spectral_max (default 1000): the leading eigenvector is computed on
//    m = spectral_max anchor correspondences (the top m by z, or an even stride without z) and
//    extended to all N by one power step of the full M restricted to the anchor columns
//    (Nystrom extension, v = M[:, S] v_S). Reason: the exact power iteration needs ~10 passes
//    over N^2 pairs (25M at N = 5000, ~50 ms on 2 cores) which alone exceeds the time budget;
//    the extension costs one pass over N*m pairs. spectral_max <= 0 gives the exact spectral step
//    (dense float32 M up to N = 8000, recomputed row-blockwise beyond).
//  * CM = min(D_a, D_b) * L_ab, L the length-consistency term inside the consensus set with
//    L_aa = 1, so that correspondences that are not rigidly consistent with each other get no
//    weight however similar their features; the paper's min(D_a, D_b) alone is cm_length = false.
//  * The SVD weights of each consensus set are |v| / max|v| (the fit is invariant to the scale
//    of the weights except through the 1e-5 normaliser, which this keeps negligible).
//  * Hypotheses are scored with float32 residuals (SIMD); refinement and the final inlier mask
//    use float64.
//  * N_s = ceil(seed_ratio * N - 1e-9), so that 0.3 * 10 (= 3.0000000000000004) gives 3.
//  * Scores are divided by their maximum first, so FSR does not depend on their scale (the
//    SVD's 1e-5 normaliser and 1e-8 degeneracy test assume weights of order one).
#include "oaaformer/fsr.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <numeric>
#include <sstream>
#include <stdexcept>
#include <string>

#include "fsr_kernels.h"
#include "oaaformer/neighbors.h"
#include "oaaformer/parallel.h"
#include "oaaformer/power_iteration.h"
#include "oaaformer/svd.h"

namespace oaaformer {

namespace {

using fsr_detail::SoaView;

constexpr const char* kFunc = "fsr";
constexpr Index kDenseMax = 8000;   // store M (float32) up to this N
constexpr Index kSerialMax = 2048;  // dense spectral steps up to this size run on one thread

[[noreturn]] void fail(const std::string& what) {
  throw std::invalid_argument(std::string(kFunc) + ": " + what);
}

template <class T>
void check_finite(const char* arg, const T* a, Index rows, Index cols) {
  const Index total = rows * cols;
  for (Index i = 0; i < total; ++i) {
    if (!std::isfinite(a[i])) {
      std::ostringstream os;
      os << arg << " must have finite values, got " << a[i] << " at row " << i / cols;
      if (cols > 1) os << ", column " << i % cols;
      fail(os.str());
    }
  }
}

void check_option(bool ok, const char* name, const std::string& expected, double got) {
  if (!ok) {
    std::ostringstream os;
    os << name << " must be " << expected << ", got " << got;
    fail(os.str());
  }
}

void validate(const double* src, const double* ref, Index n, const double* scores,
              const float* src_feats, const float* ref_feats, Index dim, const FsrOptions& o) {
  if (n < 0) fail("src_corr must have >= 0 rows, got " + std::to_string(n));
  if (n > 0 && (src == nullptr || ref == nullptr)) fail("src_corr/ref_corr must not be null");
  if (dim < 0) fail("src_feats must have >= 0 columns, got " + std::to_string(dim));
  if (dim > 0 && n > 0 && (src_feats == nullptr || ref_feats == nullptr)) {
    fail("src_feats and ref_feats must both be given (or both omitted)");
  }
  check_option(std::isfinite(o.acceptance_radius) && o.acceptance_radius > 0, "acceptance_radius",
               "a finite number > 0", o.acceptance_radius);
  check_option(std::isfinite(o.compat_radius), "compat_radius",
               "finite (<= 0 means acceptance_radius)", o.compat_radius);
  check_option(std::isfinite(o.nms_radius), "nms_radius", "finite (< 0 means acceptance_radius)",
               o.nms_radius);
  check_option(std::isfinite(o.seed_ratio) && o.seed_ratio > 0 && o.seed_ratio <= 1, "seed_ratio",
               "in (0, 1]", o.seed_ratio);
  check_option(o.k >= 3, "k", ">= 3", static_cast<double>(o.k));
  check_option(std::isfinite(o.sigma_s) && o.sigma_s >= 0, "sigma_s", "a finite number >= 0",
               o.sigma_s);
  check_option(o.refine_steps >= 0, "refine_steps", ">= 0", o.refine_steps);
  check_option(o.power_iterations >= 1, "power_iterations", ">= 1", o.power_iterations);
  check_option(std::isfinite(o.power_tol) && o.power_tol >= 0, "power_tol", "a finite number >= 0",
               o.power_tol);
  check_option(o.spectral_max <= 0 || o.spectral_max >= 3, "spectral_max", "<= 0 (exact) or >= 3",
               static_cast<double>(o.spectral_max));
  check_option(std::isfinite(o.svd_eps) && o.svd_eps >= 0, "svd_eps", "a finite number >= 0",
               o.svd_eps);
  const int ss = static_cast<int>(o.seed_score), ks = static_cast<int>(o.knn_space);
  check_option(ss >= 0 && ss <= 2, "seed_score", "eig_conf, eig or conf", ss);
  check_option(ks >= 0 && ks <= 2, "knn_space", "compat, xyz or score", ks);
  check_finite("src_corr", src, n, 3);
  check_finite("ref_corr", ref, n, 3);
  if (scores) {
    check_finite("scores", scores, n, 1);
    for (Index i = 0; i < n; ++i) {
      if (scores[i] < 0) {
        std::ostringstream os;
        os << "scores must be >= 0, got " << scores[i] << " at index " << i;
        fail(os.str());
      }
    }
  }
  if (dim > 0) {
    check_finite("src_feats", src_feats, n, dim);
    check_finite("ref_feats", ref_feats, n, dim);
  }
}

// float32 structure-of-arrays copy of the rows `rows` of src/ref.
struct Soa {
  std::vector<float> px, py, pz, qx, qy, qz;
  Soa(const double* src, const double* ref, const std::vector<Index>& rows) {
    const size_t m = rows.size();
    for (auto* v : {&px, &py, &pz, &qx, &qy, &qz}) v->resize(m);
    for (size_t i = 0; i < m; ++i) {
      const double* a = src + 3 * rows[i];
      const double* b = ref + 3 * rows[i];
      px[i] = static_cast<float>(a[0]), py[i] = static_cast<float>(a[1]);
      pz[i] = static_cast<float>(a[2]);
      qx[i] = static_cast<float>(b[0]), qy[i] = static_cast<float>(b[1]);
      qz[i] = static_cast<float>(b[2]);
    }
  }
  SoaView view() const {
    return SoaView{px.data(), py.data(), pz.data(), qx.data(), qy.data(), qz.data()};
  }
  Index size() const { return static_cast<Index>(px.size()); }
  void point(Index i, float* p, float* q) const {
    p[0] = px[i], p[1] = py[i], p[2] = pz[i];
    q[0] = qx[i], q[1] = qy[i], q[2] = qz[i];
  }
};

// Power iteration (power_iteration.h) on a dense row-major float32 (n, n) matrix, rows by dot16.
void dense_power_iteration(const std::vector<float>& M, Index n, double* v, const FsrOptions& o,
                           int threads) {
  auto matvec = [&](const double* x, double* y) {
#pragma omp parallel for num_threads(threads) if (threads > 1) schedule(static)
    for (Index i = 0; i < n; ++i) y[i] = fsr_detail::dot16(M.data() + i * n, x, n);
  };
  power_iteration(matvec, n, v, o.power_iterations, o.power_tol);
}

// The top m of 0..n-1 by z descending (ties: lower index), returned in increasing index order.
std::vector<Index> top_by_z(const std::vector<double>& z, Index m) {
  std::vector<Index> order(z.size());
  std::iota(order.begin(), order.end(), Index(0));
  if (m < static_cast<Index>(order.size())) {
    std::nth_element(order.begin(), order.begin() + m, order.end(),
                     [&](Index a, Index b) { return z[a] > z[b] || (z[a] == z[b] && a < b); });
    order.resize(static_cast<size_t>(m));
  }
  std::sort(order.begin(), order.end());
  return order;
}

// Leading eigenvector of M over the rows of `c` (the spectral step); see the header
// comment for the anchor (Nystrom) variant used when n > spectral_max.
std::vector<double> spectral_vector(const Soa& c, const std::vector<double>* z, const FsrOptions& o,
                                    float inv_dc2, int threads) {
  const Index n = c.size();
  const SoaView cv = c.view();
  std::vector<double> v(static_cast<size_t>(n));
  if (o.spectral_max <= 0 || n <= o.spectral_max) {
    if (n <= kDenseMax) {
      // Up to kSerialMax rows the whole step takes ~1 ms on one core; threads would add 11
      // fork/joins (each up to a time slice on a loaded machine) for little gain.
      const int th = n <= kSerialMax ? 1 : threads;
      std::vector<float> M(static_cast<size_t>(n * n));
#pragma omp parallel for num_threads(th) if (th > 1) schedule(static)
      for (Index i = 0; i < n; ++i) {
        float p[3], q[3];
        c.point(i, p, q);
        fsr_detail::compat_row(p, q, cv, n, inv_dc2, M.data() + i * n);
        M[i * n + i] = 0.0f;
      }
      dense_power_iteration(M, n, v.data(), o, th);
    } else {  // blockwise: recompute each row of M inside every matvec
      auto matvec = [&](const double* x, double* y) {
#pragma omp parallel num_threads(threads) if (threads > 1)
        {
          std::vector<float> row(static_cast<size_t>(n));
#pragma omp for schedule(static)
          for (Index i = 0; i < n; ++i) {
            float p[3], q[3];
            c.point(i, p, q);
            fsr_detail::compat_row(p, q, cv, n, inv_dc2, row.data());
            row[i] = 0.0f;
            y[i] = fsr_detail::dot16(row.data(), x, n);
          }
        }
      };
      power_iteration(matvec, n, v.data(), o.power_iterations, o.power_tol);
    }
    return v;
  }

  // Anchors S: the top m by z, else an even stride; kept in increasing index order.
  const Index m = o.spectral_max;
  std::vector<Index> anchors;
  anchors.reserve(static_cast<size_t>(m));
  if (z) {
    anchors = top_by_z(*z, m);
  } else {
    for (Index r = 0; r < m; ++r) {
      anchors.push_back(static_cast<Index>((static_cast<double>(r) + 0.5) * n / m));
    }
  }
  std::vector<Index> anchor_pos(static_cast<size_t>(n), -1);
  for (Index r = 0; r < m; ++r) anchor_pos[anchors[r]] = r;
  Soa a(nullptr, nullptr, {});  // empty, filled from c below
  for (auto* vec : {&a.px, &a.py, &a.pz, &a.qx, &a.qy, &a.qz}) vec->resize(m);
  for (Index r = 0; r < m; ++r) {
    const Index i = anchors[r];
    a.px[r] = c.px[i], a.py[r] = c.py[i], a.pz[r] = c.pz[i];
    a.qx[r] = c.qx[i], a.qy[r] = c.qy[i], a.qz[r] = c.qz[i];
  }
  const SoaView av = a.view();
  const int th = m <= kSerialMax ? 1 : threads;
  std::vector<float> M(static_cast<size_t>(m * m));
#pragma omp parallel for num_threads(th) if (th > 1) schedule(static)
  for (Index r = 0; r < m; ++r) {
    float p[3], q[3];
    a.point(r, p, q);
    fsr_detail::compat_row(p, q, av, m, inv_dc2, M.data() + r * m);
    M[r * m + r] = 0.0f;
  }
  std::vector<double> va(static_cast<size_t>(m));
  dense_power_iteration(M, m, va.data(), o, th);
#pragma omp parallel num_threads(threads) if (threads > 1)
  {
    std::vector<float> row(static_cast<size_t>(m));
#pragma omp for schedule(dynamic, 64)
    for (Index i = 0; i < n; ++i) {
      float p[3], q[3];
      c.point(i, p, q);
      fsr_detail::compat_row(p, q, av, m, inv_dc2, row.data());
      if (anchor_pos[i] >= 0) row[anchor_pos[i]] = 0.0f;  // M_ii = 0
      v[i] = fsr_detail::dot16(row.data(), va.data(), m);
    }
  }
  double sq = 0.0;
  for (Index i = 0; i < n; ++i) sq += v[i] * v[i];
  const double nrm = std::sqrt(sq);
  if (nrm <
      1e-12) {  // nothing compatible with the anchors: uniform, as power_iteration.h for A = 0
    std::fill(v.begin(), v.end(), 1.0 / std::sqrt(static_cast<double>(n)));
  } else {
    for (auto& x : v) x /= nrm;
  }
  return v;
}

// Radius NMS: i is a local maximum if s_i >= s_j for every j != i with
// |p_i - p_j| < R (float64). Neighbours are found through a spatial hash of cells of size R;
// colliding cells only add candidates, every candidate is checked by its true distance.
std::vector<uint8_t> local_maxima(const double* src, const std::vector<Index>& rows,
                                  const std::vector<double>& s, double R) {
  const Index n = static_cast<Index>(rows.size());
  std::vector<uint8_t> is_max(static_cast<size_t>(n), 1);
  if (!(R > 0) || n < 2) return is_max;
  constexpr double kClamp = 1099511627776.0;  // 2^40 cells per axis; merging cells is harmless
  std::vector<int64_t> cell(static_cast<size_t>(3 * n));
  for (Index i = 0; i < n; ++i) {
    for (int d = 0; d < 3; ++d) {
      double c = std::floor(src[3 * rows[i] + d] / R);
      c = std::min(std::max(c, -kClamp), kClamp);
      cell[3 * i + d] = static_cast<int64_t>(c);
    }
  }
  uint64_t buckets = 1;
  while (buckets < static_cast<uint64_t>(2 * n)) buckets <<= 1;
  auto bucket_of = [&](int64_t x, int64_t y, int64_t z) {
    uint64_t h = static_cast<uint64_t>(x) * 0x9E3779B97F4A7C15ull;
    h ^= static_cast<uint64_t>(y) * 0xC2B2AE3D27D4EB4Full + (h << 6) + (h >> 2);
    h ^= static_cast<uint64_t>(z) * 0x165667B19E3779F9ull + (h << 6) + (h >> 2);
    h ^= h >> 29;
    return static_cast<size_t>(h & (buckets - 1));
  };
  std::vector<Index> start(static_cast<size_t>(buckets + 1), 0), items(static_cast<size_t>(n));
  std::vector<size_t> bucket(static_cast<size_t>(n));
  for (Index i = 0; i < n; ++i) {
    bucket[i] = bucket_of(cell[3 * i], cell[3 * i + 1], cell[3 * i + 2]);
    ++start[bucket[i] + 1];
  }
  for (uint64_t b = 0; b < buckets; ++b) start[b + 1] += start[b];
  {
    std::vector<Index> fill(start.begin(), start.end() - 1);
    for (Index i = 0; i < n; ++i) items[fill[bucket[i]]++] = i;
  }
  const double R2 = R * R;
  for (Index i = 0; i < n; ++i) {  // serial: cheap, and one parallel region fewer
    const double* pi = src + 3 * rows[i];
    bool best = true;
    for (int dx = -1; dx <= 1 && best; ++dx) {
      for (int dy = -1; dy <= 1 && best; ++dy) {
        for (int dz = -1; dz <= 1 && best; ++dz) {
          const size_t b = bucket_of(cell[3 * i] + dx, cell[3 * i + 1] + dy, cell[3 * i + 2] + dz);
          for (Index t = start[b]; t < start[b + 1]; ++t) {
            const Index j = items[t];
            if (j == i || !(s[j] > s[i])) continue;
            const double* pj = src + 3 * rows[j];
            const double ex = pi[0] - pj[0], ey = pi[1] - pj[1], ez = pi[2] - pj[2];
            if (ex * ex + ey * ey + ez * ez < R2) {
              best = false;
              break;
            }
          }
        }
      }
    }
    is_max[i] = best ? 1 : 0;
  }
  return is_max;
}

}  // namespace

FsrResult fsr_register(const double* src, const double* ref, Index n, const double* scores,
                       const float* src_feats, const float* ref_feats, Index dim,
                       const FsrOptions& o) {
  validate(src, ref, n, scores, src_feats, ref_feats, dim, o);
  FsrResult res;
  res.num_correspondences = n;
  res.inlier_mask.assign(static_cast<size_t>(n), 0);
  if (n < 3) {
    res.message = "fewer than 3 correspondences (got " + std::to_string(n) + ")";
    return res;
  }
  if (scores && std::all_of(scores, scores + n, [](double x) { return x == 0.0; })) {
    res.message = "all scores are zero (pass scores=None to use spectral confidence)";
    return res;
  }
  const int threads = resolve_threads(o.num_threads);
  const double tau = o.acceptance_radius;
  const double dc = o.compat_radius > 0 ? o.compat_radius : tau;
  const double R = o.nms_radius >= 0 ? o.nms_radius : tau;
  const float inv_dc2 = static_cast<float>(1.0 / (dc * dc));
  const bool have_z = scores != nullptr;
  const bool have_f = dim > 0;
  const bool need_spectral = !have_z || o.seed_score != FsrSeedScore::Conf;

  // Step 0: the working set (top max_corr by confidence), kept in input order.
  std::vector<Index> used(static_cast<size_t>(n));
  std::iota(used.begin(), used.end(), Index(0));
  std::vector<double> z_all, v_all;
  if (have_z) {  // scale-free: z / max z (the 1e-5 SVD normaliser and 1e-8 check see [0, 1])
    const double zmax = *std::max_element(scores, scores + n);
    z_all.resize(static_cast<size_t>(n));
    for (Index i = 0; i < n; ++i) z_all[i] = scores[i] / zmax;
  } else {  // confidence from spectral matching on the correspondences themselves
    const Soa all(src, ref, used);
    v_all = spectral_vector(all, nullptr, o, inv_dc2, threads);
    const double vmax = *std::max_element(v_all.begin(), v_all.end());
    z_all.resize(static_cast<size_t>(n));
    for (Index i = 0; i < n; ++i) z_all[i] = vmax > 0 ? v_all[i] / vmax : 1.0;
  }
  if (o.max_corr > 0 && n > o.max_corr) used = top_by_z(z_all, o.max_corr);
  const Index N = static_cast<Index>(used.size());
  res.num_used = N;
  res.used_idx = used;
  const Soa W(src, ref, used);
  const SoaView wv = W.view();
  std::vector<double> z(static_cast<size_t>(N)), v;
  for (Index i = 0; i < N; ++i) z[i] = z_all[used[i]];
  if (need_spectral) {
    if (have_z) {
      v = spectral_vector(W, &z, o, inv_dc2, threads);
    } else {
      v.resize(static_cast<size_t>(N));
      for (Index i = 0; i < N; ++i) v[i] = v_all[used[i]];
    }
  }
  std::vector<double> fdist;  // |f_src - f_ref|^2 per working correspondence
  if (have_f) {
    fdist.resize(static_cast<size_t>(N));
    for (Index i = 0; i < N; ++i) {
      const float* a = src_feats + dim * used[i];
      const float* b = ref_feats + dim * used[i];
      double acc = 0.0;
      for (Index d = 0; d < dim; ++d) {
        const double e = static_cast<double>(a[d]) - static_cast<double>(b[d]);
        acc += e * e;
      }
      fdist[i] = acc;
    }
  }

  // Steps 2-3: seed scores and radius NMS.
  std::vector<double> s(static_cast<size_t>(N));
  for (Index i = 0; i < N; ++i) {
    s[i] = o.seed_score == FsrSeedScore::EigConf ? v[i] * z[i]
           : o.seed_score == FsrSeedScore::Eig   ? v[i]
                                                 : z[i];
  }
  const std::vector<uint8_t> is_max = local_maxima(src, used, s, R);
  std::vector<Index> seeds;
  for (Index i = 0; i < N; ++i) {
    if (is_max[i]) seeds.push_back(i);
  }
  std::sort(seeds.begin(), seeds.end(),
            [&](Index a, Index b) { return s[a] > s[b] || (s[a] == s[b] && a < b); });
  const Index max_seeds = std::max<Index>(
      1, static_cast<Index>(std::ceil(o.seed_ratio * static_cast<double>(N) - 1e-9)));
  if (static_cast<Index>(seeds.size()) > max_seeds) seeds.resize(static_cast<size_t>(max_seeds));
  const Index S = static_cast<Index>(seeds.size());
  const Index k = std::min(o.k, N);
  res.k_used = k;

  // Steps 4-7 run per seed in ONE parallel region (consensus set, CM, weights, weighted SVD,
  // inlier count): on a loaded machine every fork/join of a parallel region can cost a
  // scheduler time slice, so the pipeline keeps them to a minimum.
  std::vector<Index> cs(static_cast<size_t>(S * k));
  if (o.knn_space == FsrKnnSpace::Xyz) {
    std::vector<float> sp(static_cast<size_t>(3 * N)), qp(static_cast<size_t>(3 * S));
    for (Index i = 0; i < N; ++i) {
      for (int d = 0; d < 3; ++d) sp[3 * i + d] = static_cast<float>(src[3 * used[i] + d]);
    }
    for (Index t = 0; t < S; ++t) {
      for (int d = 0; d < 3; ++d) qp[3 * t + d] = sp[3 * seeds[t] + d];
    }
    std::vector<float> sq(static_cast<size_t>(S * k));
    const Index ql = S, sl = N;
    knn(PointsView{qp.data(), S}, PointsView{sp.data(), N}, LengthsView{&ql, 1},
        LengthsView{&sl, 1}, k, threads, cs.data(), sq.data());
    for (Index t = 0; t < S; ++t) {  // the seed itself must belong to its set
      Index* out = cs.data() + t * k;
      if (std::find(out, out + k, seeds[t]) == out + k) out[k - 1] = seeds[t];
    }
  } else if (o.knn_space == FsrKnnSpace::Score) {  // the k nearest in |z_i - z_j|
    std::vector<Index> asc(static_cast<size_t>(N));
    std::iota(asc.begin(), asc.end(), Index(0));
    std::sort(asc.begin(), asc.end(),
              [&](Index a, Index b) { return z[a] < z[b] || (z[a] == z[b] && a < b); });
    std::vector<Index> pos(static_cast<size_t>(N));
    for (Index r = 0; r < N; ++r) pos[asc[r]] = r;
    for (Index t = 0; t < S; ++t) {
      Index* out = cs.data() + t * k;
      const Index c0 = pos[seeds[t]];
      Index lo = c0 - 1, hi = c0 + 1, filled = 0;
      out[filled++] = seeds[t];
      while (filled < k) {
        const bool can_lo = lo >= 0, can_hi = hi < N;
        bool take_lo;
        if (can_lo && can_hi) {
          const double dl = z[seeds[t]] - z[asc[lo]], dh = z[asc[hi]] - z[seeds[t]];
          take_lo = dl < dh || (dl == dh && asc[lo] < asc[hi]);
        } else {
          take_lo = can_lo;
        }
        out[filled++] = take_lo ? asc[lo--] : asc[hi++];
      }
    }
  }

  std::vector<RigidFit> hyp(static_cast<size_t>(S));
  std::vector<double> cs_w(static_cast<size_t>(S * k));
  std::vector<float> rt(static_cast<size_t>(12 * S));
  const float tau2f = static_cast<float>(tau * tau);
  res.hyp_inliers.assign(static_cast<size_t>(S), -1);
  const bool use_length = o.cm_length || !have_f;
#pragma omp parallel num_threads(threads) if (threads > 1 && S > 1)
  {
    std::vector<float> row;
    std::vector<int32_t> cand;
    std::vector<Index> zero_rows;
    if (o.knn_space == FsrKnnSpace::Compat) {
      row.resize(static_cast<size_t>(N));
      cand.resize(static_cast<size_t>(N));
    }
    std::vector<double> D(static_cast<size_t>(k)), CM(static_cast<size_t>(k * k)),
        ev(static_cast<size_t>(k));
    std::vector<Index> rows(static_cast<size_t>(k));
#pragma omp for schedule(dynamic, 4)
    for (Index t = 0; t < S; ++t) {
      Index* mem = cs.data() + t * k;
      // Step 4 (compat): the k best by M_{s,j} (M_ss = +inf), ties by larger z, lower index.
      if (o.knn_space == FsrKnnSpace::Compat) {
        const Index sd = seeds[t];
        float p[3], q[3];
        W.point(sd, p, q);
        // M_ss = 1 - 0 = 1 > 0, so the seed is among the positive entries; rank it first.
        const Index npos =
            fsr_detail::compat_row_positive(p, q, wv, N, inv_dc2, row.data(), cand.data());
        row[sd] = std::numeric_limits<float>::infinity();
        auto better = [&](Index a, Index b) {
          return row[a] > row[b] || (row[a] == row[b] && (z[a] > z[b] || (z[a] == z[b] && a < b)));
        };
        const auto first = cand.begin(), last = cand.begin() + npos;
        if (npos >= k) {
          std::nth_element(first, first + (k - 1), last, better);
          std::sort(first, first + k, better);
          std::copy(first, first + k, mem);
        } else {  // fill with zero-compatibility rows by z, then index
          std::sort(first, last, better);
          std::copy(first, last, mem);
          zero_rows.clear();
          for (Index j = 0; j < N; ++j) {
            if (!(row[j] > 0.0f)) zero_rows.push_back(j);
          }
          const Index need = k - npos;
          std::partial_sort(
              zero_rows.begin(), zero_rows.begin() + need, zero_rows.end(),
              [&](Index a, Index b) { return z[a] > z[b] || (z[a] == z[b] && a < b); });
          std::copy(zero_rows.begin(), zero_rows.begin() + need, mem + npos);
        }
      }
      // Step 5: CM = feature term x length term inside the set.
      for (Index a = 0; a < k; ++a) rows[a] = used[mem[a]];
      if (have_f) {
        double dmax = 0.0;
        for (Index a = 0; a < k; ++a) dmax = std::max(dmax, fdist[mem[a]]);
        double mean = 0.0;
        for (Index a = 0; a < k; ++a) {
          D[a] = dmax < 1e-12 ? 1.0 : 1.0 - fdist[mem[a]] / dmax;
          mean += D[a];
        }
        mean /= static_cast<double>(k);
        for (Index a = 0; a < k; ++a) D[a] = 1.0 / (1.0 + std::exp(-(D[a] - mean) * o.sigma_s));
      }
      for (Index a = 0; a < k; ++a) {
        const double* pa = src + 3 * rows[a];
        const double* qa = ref + 3 * rows[a];
        for (Index b = a; b < k; ++b) {
          double L = 1.0;
          if (use_length && b != a) {
            const double* pb = src + 3 * rows[b];
            const double* qb = ref + 3 * rows[b];
            const double dp =
                std::sqrt((pa[0] - pb[0]) * (pa[0] - pb[0]) + (pa[1] - pb[1]) * (pa[1] - pb[1]) +
                          (pa[2] - pb[2]) * (pa[2] - pb[2]));
            const double dq =
                std::sqrt((qa[0] - qb[0]) * (qa[0] - qb[0]) + (qa[1] - qb[1]) * (qa[1] - qb[1]) +
                          (qa[2] - qb[2]) * (qa[2] - qb[2]));
            const double e = dp - dq;
            L = std::max(0.0, 1.0 - e * e / (dc * dc));
          }
          double val = (have_f ? std::min(D[a], D[b]) : 1.0) * L;
          if (a == b && o.cm_zero_diag) val = 0.0;
          CM[a * k + b] = val;
          CM[b * k + a] = val;
        }
      }
      // Step 6: weights |v| / max |v|, weighted SVD.
      power_iteration_dense(CM.data(), k, ev.data(), o.power_iterations, o.power_tol, 1);
      double wmax = 0.0;
      for (Index a = 0; a < k; ++a) wmax = std::max(wmax, std::fabs(ev[a]));
      double* w = cs_w.data() + t * k;
      for (Index a = 0; a < k; ++a) w[a] = wmax > 0 ? std::fabs(ev[a]) / wmax : 0.0;
      hyp[t] = weighted_svd(src, ref, w, k, o.svd_eps, rows.data());
      // Step 7 (scoring): inliers over all working correspondences, float32 SIMD.
      float* h = rt.data() + 12 * t;
      for (int r = 0; r < 3; ++r) {
        for (int c = 0; c < 3; ++c) h[3 * r + c] = static_cast<float>(hyp[t].R(r, c));
        h[9 + r] = static_cast<float>(hyp[t].t[r]);
      }
      if (hyp[t].ok) res.hyp_inliers[t] = fsr_detail::count_inliers(h, wv, N, tau2f);
    }
  }

  // Step 7 (selection): most inliers; ties -> larger inlier sum of z -> earlier seed.
  Index best = -1, best_count = -1;
  for (Index t = 0; t < S; ++t) best_count = std::max(best_count, res.hyp_inliers[t]);
  if (best_count >= 0) {
    double best_zsum = -1.0;
    std::vector<uint8_t> flags(static_cast<size_t>(N));
    for (Index t = 0; t < S; ++t) {
      if (res.hyp_inliers[t] != best_count) continue;
      fsr_detail::count_inliers(rt.data() + 12 * t, wv, N, tau2f, flags.data());
      double zsum = 0.0;
      for (Index j = 0; j < N; ++j) zsum += flags[j] ? z[j] : 0.0;
      if (zsum > best_zsum) best_zsum = zsum, best = t;  // strict: the earlier seed keeps ties
    }
  }

  res.seed_idx.resize(static_cast<size_t>(S));
  for (Index t = 0; t < S; ++t) res.seed_idx[t] = used[seeds[t]];
  res.best_seed = best;
  res.confidence = z;
  res.spectral = v;
  if (o.return_hypotheses) {
    res.hypotheses.resize(static_cast<size_t>(16 * S));
    res.hypothesis_ok.resize(static_cast<size_t>(S));
    res.consensus.resize(static_cast<size_t>(S * k));
    res.consensus_weights = cs_w;
    for (Index t = 0; t < S; ++t) {
      Eigen::Map<Eigen::Matrix<double, 4, 4, Eigen::RowMajor>>(res.hypotheses.data() + 16 * t) =
          hyp[t].matrix();
      res.hypothesis_ok[t] = hyp[t].ok;
      for (Index a = 0; a < k; ++a) res.consensus[t * k + a] = used[cs[t * k + a]];
    }
  }

  // Residual test in float64 over the working set.
  auto inliers_of = [&](const RigidFit& f, std::vector<uint8_t>& mask) {
    mask.assign(static_cast<size_t>(N), 0);
    const double tau2 = tau * tau;
    for (Index j = 0; j < N; ++j) {
      const double* p = src + 3 * used[j];
      const double* q = ref + 3 * used[j];
      const Eigen::Vector3d r =
          f.R * Eigen::Vector3d(p[0], p[1], p[2]) + f.t - Eigen::Vector3d(q[0], q[1], q[2]);
      mask[j] = r.squaredNorm() < tau2;
    }
  };

  RigidFit cur;
  if (best >= 0) {
    cur = hyp[best];
    res.status = 0;
  } else {  // Step 9: every hypothesis degenerate -> weighted SVD on all of C
    cur = weighted_svd(src, ref, z.data(), N, o.svd_eps, used.data());
    if (!cur.ok) {
      res.status = 2;
      res.message =
          "degenerate input: every hypothesis and the weighted SVD on all "
          "correspondences are degenerate (collinear or coincident points)";
      return res;
    }
    res.status = 1;
    res.message = "every hypothesis was degenerate; weighted SVD on all correspondences";
  }

  // Step 8: refinement.
  std::vector<uint8_t> mask, next;
  inliers_of(cur, mask);
  std::vector<double> w(static_cast<size_t>(N));
  for (int step = 0; step < o.refine_steps; ++step) {
    for (Index j = 0; j < N; ++j) w[j] = mask[j] ? z[j] : 0.0;
    const RigidFit fit = weighted_svd(src, ref, w.data(), N, o.svd_eps, used.data());
    if (!fit.ok) break;
    cur = fit;
    ++res.refine_iterations;
    inliers_of(cur, next);
    if (next == mask) break;
    mask.swap(next);
  }

  res.transform = cur.matrix();
  const double tau2 = tau * tau;
  Index count = 0;
  for (Index j = 0; j < n; ++j) {
    const Eigen::Vector3d r = cur.R * Eigen::Vector3d(src[3 * j], src[3 * j + 1], src[3 * j + 2]) +
                              cur.t - Eigen::Vector3d(ref[3 * j], ref[3 * j + 1], ref[3 * j + 2]);
    res.inlier_mask[j] = r.squaredNorm() < tau2;
    count += res.inlier_mask[j];
  }
  res.num_inliers = count;
  return res;
}

}  // namespace oaaformer

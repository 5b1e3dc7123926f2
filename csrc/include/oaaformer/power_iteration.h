// Leading eigenvector of a symmetric non-negative matrix by power iteration.
//
//   v_0 = 1/sqrt(n);  repeat at most max_iters times:
//     y = A v;  if ||y|| < 1e-12: stop and keep v (A == 0: v stays uniform);
//     v_new = y / (||y|| + 1e-6);  stop after this step when max|v_new - v| < tol.
// A is non-negative, so v stays non-negative (Perron-Frobenius). The matvec is supplied by the
// caller (dense, implicit or blocked), so one implementation serves the spatial matrix M and
// the per-seed compatibility matrices CM. Everything is float64 and sequential in index order
// except inside the caller's matvec, which must itself be deterministic.
#pragma once
#include <cmath>
#include <vector>

#include "oaaformer/types.h"

namespace oaaformer {

struct PowerIterationInfo {
  int iterations = 0;      // matvecs performed
  bool converged = false;  // stopped on max|v_t - v_{t-1}| < tol
  bool zero = false;       // stopped on ||A v|| < 1e-12 (v left as it was)
  double norm = 0.0;       // ||A v|| of the last matvec (an estimate of the leading eigenvalue)
};

constexpr int kPowerMaxIters = 10;  // SC2-PCR value
constexpr double kPowerTol = 1e-6;

// matvec(const double* v, double* y) computes y = A v for vectors of length n.
// v (n,) is the output (overwritten). n == 0 returns at once.
template <class MatVec>
PowerIterationInfo power_iteration(MatVec&& matvec, Index n, double* v,
                                   int max_iters = kPowerMaxIters, double tol = kPowerTol) {
  PowerIterationInfo info;
  if (n <= 0) return info;
  const double v0 = 1.0 / std::sqrt(static_cast<double>(n));
  for (Index i = 0; i < n; ++i) v[i] = v0;
  std::vector<double> y(static_cast<size_t>(n));
  for (int it = 0; it < max_iters; ++it) {
    matvec(static_cast<const double*>(v), y.data());
    ++info.iterations;
    double sq = 0.0;
    for (Index i = 0; i < n; ++i) sq += y[i] * y[i];
    const double nrm = std::sqrt(sq);
    info.norm = nrm;
    if (!(nrm >= 1e-12)) {  // A v == 0 (or NaN): keep the current vector
      info.zero = true;
      return info;
    }
    const double inv = 1.0 / (nrm + 1e-6);
    double change = 0.0;
    for (Index i = 0; i < n; ++i) {
      const double vn = y[i] * inv;
      change = std::fmax(change, std::fabs(vn - v[i]));
      v[i] = vn;
    }
    if (change < tol) {
      info.converged = true;
      return info;
    }
  }
  return info;
}

// Dense row-major (n, n) float64 / float32 matrix; rows are independent dot products in index
// order, parallel over rows when num_threads > 1 (results identical for any thread count).
PowerIterationInfo power_iteration_dense(const double* A, Index n, double* v,
                                         int max_iters = kPowerMaxIters, double tol = kPowerTol,
                                         int num_threads = 1);
PowerIterationInfo power_iteration_dense(const float* A, Index n, double* v,
                                         int max_iters = kPowerMaxIters, double tol = kPowerTol,
                                         int num_threads = 1);

}  // namespace oaaformer

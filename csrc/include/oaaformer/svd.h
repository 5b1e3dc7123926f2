// Weighted rigid fit (Kabsch / Arun) in float64.
//
// Maps src onto ref: ref_i ~= R src_i + t. Steps:
//   1. w_i <- max(w_i, 0); degenerate if sum(w) < 1e-8 or fewer than 3 weights are > 0;
//      w <- w / (sum(w) + eps)  (GeoTransformer's normaliser; eps = 1e-5 by default);
//   2. centroids p = sum w_i src_i, q = sum w_i ref_i;
//   3. H = sum w_i (src_i - p)(ref_i - q)^T = U S V^T (Eigen JacobiSVD<Matrix3d>);
//      degenerate if s_2 <= 1e-9 s_1 (collinear; "<=" also catches H = 0, coincident points);
//   4. R = V diag(1, 1, s) U^T with s = sign det(V U^T) and sign(0) := +1; t = q - R p.
// A degenerate fit returns ok = false and the identity. Sums run in index order, so a result
// never depends on the thread count or on how a batch is split.
#pragma once
#include <Eigen/Core>

#include "oaaformer/types.h"

namespace oaaformer {

struct RigidFit {
  Eigen::Matrix3d R = Eigen::Matrix3d::Identity();
  Eigen::Vector3d t = Eigen::Vector3d::Zero();
  bool ok = false;

  Eigen::Matrix4d matrix() const;  // 4x4 homogeneous [R t; 0 1]
};

constexpr double kSvdEps = 1e-5;

// src, ref: (n, 3) row-major float64; w: (n,) or nullptr (all ones). If `idx` is non-null the
// fit uses rows idx[0..n) of src/ref (w is then indexed by position 0..n, not by idx).
RigidFit weighted_svd(const double* src, const double* ref, const double* w, Index n,
                      double eps = kSvdEps, const Index* idx = nullptr);

// Batched: src, ref (B, n, 3), w (B, n) or nullptr. Writes T_out (B, 4, 4) row-major and
// ok_out (B,) (1 = ok). Parallel over the batch; item b equals weighted_svd on item b alone.
// Throws std::invalid_argument on B < 0, n < 0, or non-finite src/ref/w values.
void weighted_svd_batched(const double* src, const double* ref, const double* w, Index B, Index n,
                          double eps, int num_threads, double* T_out, uint8_t* ok_out);

}  // namespace oaaformer

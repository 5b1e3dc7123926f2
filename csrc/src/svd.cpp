#include "oaaformer/svd.h"

#include <Eigen/LU>
#include <Eigen/SVD>
#include <cmath>
#include <sstream>
#include <stdexcept>
#include <string>

#include "oaaformer/parallel.h"

namespace oaaformer {

Eigen::Matrix4d RigidFit::matrix() const {
  Eigen::Matrix4d T = Eigen::Matrix4d::Identity();
  T.topLeftCorner<3, 3>() = R;
  T.topRightCorner<3, 1>() = t;
  return T;
}

RigidFit weighted_svd(const double* src, const double* ref, const double* w, Index n, double eps,
                      const Index* idx) {
  RigidFit fit;
  if (n < 3) return fit;
  auto row = [&](Index i) { return idx ? idx[i] : i; };
  auto weight = [&](Index i) {
    const double wi = w ? w[i] : 1.0;
    return wi > 0.0 ? wi : 0.0;  // w_thr = 0: non-positive weights take no part
  };
  double sum = 0.0;
  Index nonzero = 0;
  for (Index i = 0; i < n; ++i) {
    const double wi = weight(i);
    sum += wi;
    nonzero += wi > 0.0;
  }
  if (!(sum >= 1e-8) || nonzero < 3) return fit;
  const double norm = 1.0 / (sum + eps);

  Eigen::Vector3d p = Eigen::Vector3d::Zero(), q = Eigen::Vector3d::Zero();
  for (Index i = 0; i < n; ++i) {
    const double wi = weight(i) * norm;
    if (wi == 0.0) continue;
    const double* a = src + 3 * row(i);
    const double* b = ref + 3 * row(i);
    p += wi * Eigen::Vector3d(a[0], a[1], a[2]);
    q += wi * Eigen::Vector3d(b[0], b[1], b[2]);
  }
  Eigen::Matrix3d H = Eigen::Matrix3d::Zero();
  for (Index i = 0; i < n; ++i) {
    const double wi = weight(i) * norm;
    if (wi == 0.0) continue;
    const double* a = src + 3 * row(i);
    const double* b = ref + 3 * row(i);
    const Eigen::Vector3d da = Eigen::Vector3d(a[0], a[1], a[2]) - p;
    const Eigen::Vector3d db = Eigen::Vector3d(b[0], b[1], b[2]) - q;
    H.noalias() += (wi * da) * db.transpose();
  }
  Eigen::JacobiSVD<Eigen::Matrix3d> svd(H, Eigen::ComputeFullU | Eigen::ComputeFullV);
  const Eigen::Vector3d s = svd.singularValues();  // descending
  if (!(s[1] > 1e-9 * s[0])) return fit;           // collinear, coincident or H == 0
  const Eigen::Matrix3d& U = svd.matrixU();
  const Eigen::Matrix3d& V = svd.matrixV();
  const double det = (V * U.transpose()).determinant();
  Eigen::Matrix3d D = Eigen::Matrix3d::Identity();
  D(2, 2) = det < 0.0 ? -1.0 : 1.0;  // sign(0) := +1 (torch.sign would give a rank-2 "rotation")
  fit.R = V * D * U.transpose();
  fit.t = q - fit.R * p;
  fit.ok = fit.R.allFinite() && fit.t.allFinite();
  if (!fit.ok) {
    fit.R.setIdentity();
    fit.t.setZero();
  }
  return fit;
}

namespace {
void check_finite_array(const char* arg, const double* a, Index count) {
  for (Index i = 0; i < count; ++i) {
    if (!std::isfinite(a[i])) {
      std::ostringstream os;
      os << "weighted_svd: " << arg << " must have finite values, got " << a[i] << " at flat index "
         << i;
      throw std::invalid_argument(os.str());
    }
  }
}
}  // namespace

void weighted_svd_batched(const double* src, const double* ref, const double* w, Index B, Index n,
                          double eps, int num_threads, double* T_out, uint8_t* ok_out) {
  if (B < 0 || n < 0) {
    throw std::invalid_argument("weighted_svd: src must be (B, N, 3) with B, N >= 0, got B=" +
                                std::to_string(B) + ", N=" + std::to_string(n));
  }
  if (!(std::isfinite(eps) && eps >= 0.0)) {
    throw std::invalid_argument("weighted_svd: eps must be a finite number >= 0, got " +
                                std::to_string(eps));
  }
  check_finite_array("src", src, B * n * 3);
  check_finite_array("ref", ref, B * n * 3);
  if (w) check_finite_array("weights", w, B * n);
  const int threads = resolve_threads(num_threads);
  (void)threads;
#pragma omp parallel for num_threads(threads) if (threads > 1 && B > 1) schedule(static)
  for (Index b = 0; b < B; ++b) {
    const RigidFit fit =
        weighted_svd(src + 3 * n * b, ref + 3 * n * b, w ? w + n * b : nullptr, n, eps);
    Eigen::Map<Eigen::Matrix<double, 4, 4, Eigen::RowMajor>>(T_out + 16 * b) = fit.matrix();
    ok_out[b] = fit.ok ? 1 : 0;
  }
}

}  // namespace oaaformer

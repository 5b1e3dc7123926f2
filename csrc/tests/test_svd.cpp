// Weighted SVD against Horn's closed-form quaternion solution, plus the degenerate
// cases, the reflection fix and batched == single.
#include <Eigen/Dense>
#include <cmath>
#include <random>
#include <vector>

#include "oaaformer/svd.h"
#include "test_util.h"

using oaaformer::Index;
using oaaformer::RigidFit;

namespace {

Eigen::Matrix3d random_rotation(std::mt19937& g) {
  std::normal_distribution<double> nd;
  Eigen::Quaterniond q(nd(g), nd(g), nd(g), nd(g));
  return q.normalized().toRotationMatrix();
}

// Horn (1987): the optimal rotation is the quaternion of the largest eigenvalue of the 4x4
// matrix built from S = sum w (p - pbar)(q - qbar)^T; centroids use the same w / (sum + eps).
RigidFit horn(const std::vector<double>& P, const std::vector<double>& Q,
              const std::vector<double>& w, double eps) {
  const Index n = static_cast<Index>(w.size());
  double sum = 0;
  for (double x : w) sum += std::max(x, 0.0);
  Eigen::Vector3d pb = Eigen::Vector3d::Zero(), qb = Eigen::Vector3d::Zero();
  for (Index i = 0; i < n; ++i) {
    const double wi = std::max(w[i], 0.0) / (sum + eps);
    pb += wi * Eigen::Vector3d(P[3 * i], P[3 * i + 1], P[3 * i + 2]);
    qb += wi * Eigen::Vector3d(Q[3 * i], Q[3 * i + 1], Q[3 * i + 2]);
  }
  Eigen::Matrix3d S = Eigen::Matrix3d::Zero();
  for (Index i = 0; i < n; ++i) {
    const double wi = std::max(w[i], 0.0) / (sum + eps);
    S += wi * (Eigen::Vector3d(P[3 * i], P[3 * i + 1], P[3 * i + 2]) - pb) *
         (Eigen::Vector3d(Q[3 * i], Q[3 * i + 1], Q[3 * i + 2]) - qb).transpose();
  }
  const double Sxx = S(0, 0), Sxy = S(0, 1), Sxz = S(0, 2), Syx = S(1, 0), Syy = S(1, 1),
               Syz = S(1, 2), Szx = S(2, 0), Szy = S(2, 1), Szz = S(2, 2);
  Eigen::Matrix4d N;
  N << Sxx + Syy + Szz, Syz - Szy, Szx - Sxz, Sxy - Syx,  //
      Syz - Szy, Sxx - Syy - Szz, Sxy + Syx, Szx + Sxz,   //
      Szx - Sxz, Sxy + Syx, -Sxx + Syy - Szz, Syz + Szy,  //
      Sxy - Syx, Szx + Sxz, Syz + Szy, -Sxx - Syy + Szz;
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix4d> es(N);
  const Eigen::Vector4d e = es.eigenvectors().col(3);
  Eigen::Quaterniond q(e[0], e[1], e[2], e[3]);
  RigidFit f;
  f.R = q.normalized().toRotationMatrix();
  f.t = qb - f.R * pb;
  f.ok = true;
  return f;
}

void make_problem(std::mt19937& g, Index n, double noise, std::vector<double>& P,
                  std::vector<double>& Q, std::vector<double>& w, Eigen::Matrix3d& R,
                  Eigen::Vector3d& t) {
  std::uniform_real_distribution<double> u(-2.0, 2.0), uw(0.05, 1.0);
  std::normal_distribution<double> nd(0.0, noise);
  R = random_rotation(g);
  t = Eigen::Vector3d(u(g), u(g), u(g));
  P.resize(3 * n), Q.resize(3 * n), w.resize(n);
  for (Index i = 0; i < n; ++i) {
    const Eigen::Vector3d p(u(g), u(g), u(g));
    const Eigen::Vector3d q = R * p + t + Eigen::Vector3d(nd(g), nd(g), nd(g));
    for (int d = 0; d < 3; ++d) P[3 * i + d] = p[d], Q[3 * i + d] = q[d];
    w[i] = uw(g);
  }
}

}  // namespace

int main() {
  std::mt19937 g(7);
  // 1. Against Horn's closed form, noisy data, several weightings and eps values.
  for (int trial = 0; trial < 20; ++trial) {
    std::vector<double> P, Q, w;
    Eigen::Matrix3d R;
    Eigen::Vector3d t;
    make_problem(g, 5 + trial * 7, 0.05, P, Q, w, R, t);
    for (double eps : {0.0, 1e-5, 0.3}) {
      const RigidFit a = oaaformer::weighted_svd(P.data(), Q.data(), w.data(), w.size(), eps);
      const RigidFit b = horn(P, Q, w, eps);
      OAA_CHECK(a.ok);
      OAA_CHECK_NEAR((a.R - b.R).cwiseAbs().maxCoeff(), 0.0, 1e-10);
      OAA_CHECK_NEAR((a.t - b.t).cwiseAbs().maxCoeff(), 0.0, 1e-10);
      OAA_CHECK_NEAR(a.R.determinant(), 1.0, 1e-12);
    }
  }
  // 2. Exact recovery without noise (eps = 0), and the matrix() layout.
  {
    std::vector<double> P, Q, w;
    Eigen::Matrix3d R;
    Eigen::Vector3d t;
    make_problem(g, 10, 0.0, P, Q, w, R, t);
    const RigidFit a = oaaformer::weighted_svd(P.data(), Q.data(), w.data(), 10, 0.0);
    OAA_CHECK_NEAR((a.R - R).cwiseAbs().maxCoeff(), 0.0, 1e-12);
    OAA_CHECK_NEAR((a.t - t).cwiseAbs().maxCoeff(), 0.0, 1e-12);
    const Eigen::Matrix4d T = a.matrix();
    OAA_CHECK(T(3, 3) == 1.0 && T(3, 0) == 0.0 && T(0, 3) == a.t[0] && T(1, 2) == a.R(1, 2));
    // weights == nullptr means all ones
    std::vector<double> ones(10, 1.0);
    const RigidFit b = oaaformer::weighted_svd(P.data(), Q.data(), nullptr, 10);
    const RigidFit c = oaaformer::weighted_svd(P.data(), Q.data(), ones.data(), 10);
    OAA_CHECK(b.R == c.R && b.t == c.t);
    // idx gathers rows: reversed order gives the same fit up to rounding
    std::vector<Index> idx(10);
    std::vector<double> wrev(10);
    for (Index i = 0; i < 10; ++i) idx[i] = 9 - i, wrev[i] = w[9 - i];
    const RigidFit d =
        oaaformer::weighted_svd(P.data(), Q.data(), wrev.data(), 10, 0.0, idx.data());
    OAA_CHECK_NEAR((d.R - a.R).cwiseAbs().maxCoeff(), 0.0, 1e-12);
  }
  // 3. Reflection fix: q = mirror(p) would be fit best by a reflection; R must be a rotation.
  {
    std::uniform_real_distribution<double> u(-1, 1);
    std::vector<double> P(30), Q(30);
    for (int i = 0; i < 10; ++i) {
      for (int d = 0; d < 3; ++d) P[3 * i + d] = u(g);
      Q[3 * i] = -P[3 * i], Q[3 * i + 1] = P[3 * i + 1], Q[3 * i + 2] = P[3 * i + 2];
    }
    const RigidFit a = oaaformer::weighted_svd(P.data(), Q.data(), nullptr, 10);
    OAA_CHECK(a.ok);
    OAA_CHECK_NEAR(a.R.determinant(), 1.0, 1e-12);
    OAA_CHECK_NEAR((a.R * a.R.transpose() - Eigen::Matrix3d::Identity()).norm(), 0.0, 1e-12);
  }
  // 4. Planar points (rank-2 H) still give a proper rotation and exact recovery.
  {
    std::vector<double> P, Q, w;
    Eigen::Matrix3d R;
    Eigen::Vector3d t;
    make_problem(g, 12, 0.0, P, Q, w, R, t);
    for (int i = 0; i < 12; ++i) {
      P[3 * i + 2] = 0.0;
      const Eigen::Vector3d q = R * Eigen::Vector3d(P[3 * i], P[3 * i + 1], 0.0) + t;
      for (int d = 0; d < 3; ++d) Q[3 * i + d] = q[d];
    }
    const RigidFit a = oaaformer::weighted_svd(P.data(), Q.data(), w.data(), 12, 0.0);
    OAA_CHECK(a.ok);
    OAA_CHECK_NEAR((a.R - R).cwiseAbs().maxCoeff(), 0.0, 1e-10);
  }
  // 5. Degenerate cases -> ok = false and the identity.
  {
    std::vector<double> P, Q, w;
    Eigen::Matrix3d R;
    Eigen::Vector3d t;
    make_problem(g, 8, 0.0, P, Q, w, R, t);
    auto is_identity = [](const RigidFit& f) {
      return !f.ok && f.R == Eigen::Matrix3d::Identity() && f.t == Eigen::Vector3d::Zero();
    };
    OAA_CHECK(is_identity(oaaformer::weighted_svd(P.data(), Q.data(), w.data(), 2)));  // n < 3
    std::vector<double> two = {1, 1, 0, 0, 0, 0, 0, 0};  // 2 non-zero weights
    OAA_CHECK(is_identity(oaaformer::weighted_svd(P.data(), Q.data(), two.data(), 8)));
    std::vector<double> neg = {1, 1, -5, -1, 0, 0, 0, 0};  // negatives count as zero
    OAA_CHECK(is_identity(oaaformer::weighted_svd(P.data(), Q.data(), neg.data(), 8)));
    std::vector<double> tiny(8, 1e-10);  // sum < 1e-8
    OAA_CHECK(is_identity(oaaformer::weighted_svd(P.data(), Q.data(), tiny.data(), 8)));
    std::vector<double> L(24), C(24, 0.5);  // collinear and coincident source points
    for (int i = 0; i < 8; ++i) L[3 * i] = i, L[3 * i + 1] = 2.0 * i, L[3 * i + 2] = -i;
    OAA_CHECK(is_identity(oaaformer::weighted_svd(L.data(), Q.data(), nullptr, 8)));
    OAA_CHECK(is_identity(oaaformer::weighted_svd(C.data(), Q.data(), nullptr, 8)));
    OAA_CHECK(is_identity(oaaformer::weighted_svd(P.data(), C.data(), nullptr, 8)));
    // negative weights are zeroed: same fit as explicit zeros
    std::vector<double> wn = w, wz = w;
    wn[1] = -3.0, wz[1] = 0.0;
    const RigidFit a = oaaformer::weighted_svd(P.data(), Q.data(), wn.data(), 8);
    const RigidFit b = oaaformer::weighted_svd(P.data(), Q.data(), wz.data(), 8);
    OAA_CHECK(a.ok && a.R == b.R && a.t == b.t);
  }
  // 6. Batched == single, bit for bit, for 1 and 2 threads; non-finite input throws.
  {
    const Index B = 9, n = 17;
    std::vector<double> P, Q, W;
    for (Index b = 0; b < B; ++b) {
      std::vector<double> p, q, w;
      Eigen::Matrix3d R;
      Eigen::Vector3d t;
      make_problem(g, n, 0.02, p, q, w, R, t);
      if (b == 4) std::fill(w.begin(), w.end(), 0.0);  // one degenerate item
      P.insert(P.end(), p.begin(), p.end());
      Q.insert(Q.end(), q.begin(), q.end());
      W.insert(W.end(), w.begin(), w.end());
    }
    for (int threads : {1, 2}) {
      std::vector<double> T(16 * B);
      std::vector<uint8_t> ok(B);
      oaaformer::weighted_svd_batched(P.data(), Q.data(), W.data(), B, n, 1e-5, threads, T.data(),
                                      ok.data());
      for (Index b = 0; b < B; ++b) {
        const RigidFit f = oaaformer::weighted_svd(P.data() + 3 * n * b, Q.data() + 3 * n * b,
                                                   W.data() + n * b, n);
        const Eigen::Matrix4d Tf = f.matrix();
        bool same = true;
        for (int r = 0; r < 4; ++r)
          for (int c = 0; c < 4; ++c) same = same && (T[16 * b + 4 * r + c] == Tf(r, c));
        OAA_CHECK(same);
        OAA_CHECK(ok[b] == (b == 4 ? 0 : 1));
      }
    }
    std::vector<double> T(16 * B);
    std::vector<uint8_t> ok(B);
    P[5] = std::nan("");
    OAA_CHECK_THROWS(oaaformer::weighted_svd_batched(P.data(), Q.data(), W.data(), B, n, 1e-5, 1,
                                                     T.data(), ok.data()),
                     "src must have finite values");
    P[5] = 0.0;
    W[3] = INFINITY;
    OAA_CHECK_THROWS(oaaformer::weighted_svd_batched(P.data(), Q.data(), W.data(), B, n, 1e-5, 1,
                                                     T.data(), ok.data()),
                     "weights must have finite values");
  }
  return oaaformer_test::finish("test_svd");
}

// Power iteration against Eigen's SelfAdjointEigenSolver, the zero-matrix special
// case, early stopping, float == double storage and thread invariance.
#include <Eigen/Dense>
#include <cmath>
#include <random>
#include <vector>

#include "oaaformer/power_iteration.h"
#include "test_util.h"

using oaaformer::Index;

namespace {

// Random symmetric non-negative matrix; `spike` adds a rank-one block that widens the gap.
Eigen::MatrixXd random_matrix(std::mt19937& g, Index n, double spike) {
  std::uniform_real_distribution<double> u(0.0, 1.0);
  Eigen::MatrixXd A(n, n);
  for (Index i = 0; i < n; ++i)
    for (Index j = i; j < n; ++j) A(i, j) = A(j, i) = u(g);
  Eigen::VectorXd s(n);
  for (Index i = 0; i < n; ++i) s[i] = i % 3 == 0 ? 1.0 : 0.0;
  A += spike * s * s.transpose();
  return A;
}

// max |a/|a| - b/|b||, both oriented non-negative.
double direction_error(const Eigen::VectorXd& a, Eigen::VectorXd b) {
  if (b.sum() < 0) b = -b;
  return (a.normalized() - b.normalized()).cwiseAbs().maxCoeff();
}

}  // namespace

int main() {
  std::mt19937 g(11);
  // 1. Converged power iteration == Eigen's leading eigenvector.
  for (Index n : {3, 10, 57, 300}) {
    const Eigen::MatrixXd A = random_matrix(g, n, 0.0);
    Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> es(A);
    Eigen::VectorXd v(n);
    const auto info =
        oaaformer::power_iteration_dense(A.data(), n, v.data(), 10000, 1e-15, 1);  // symmetric
    OAA_CHECK(info.converged);
    OAA_CHECK_NEAR(direction_error(v, es.eigenvectors().col(n - 1)), 0.0, 1e-9);
    OAA_CHECK_NEAR(info.norm / (v.norm() * (1.0 + 1e-6 / info.norm)), es.eigenvalues()[n - 1],
                   1e-6 * es.eigenvalues()[n - 1]);
    OAA_CHECK(v.minCoeff() >= 0.0);  // Perron-Frobenius: stays non-negative
    // v = y / (|y| + 1e-6): slightly shorter than a unit vector
    OAA_CHECK_NEAR(v.norm(), info.norm / (info.norm + 1e-6), 1e-12);
  }
  // 2. Default 10 iterations on a matrix with a clear gap (the FSR regime) is already close.
  {
    const Index n = 200;
    const Eigen::MatrixXd A = random_matrix(g, n, 30.0) * 0.01;
    Eigen::SelfAdjointEigenSolver<Eigen::MatrixXd> es(A);
    Eigen::VectorXd v(n);
    const auto info = oaaformer::power_iteration_dense(A.data(), n, v.data());
    OAA_CHECK(info.iterations <= oaaformer::kPowerMaxIters);
    OAA_CHECK_NEAR(direction_error(v, es.eigenvectors().col(n - 1)), 0.0, 1e-4);
  }
  // 3. Zero matrix: the first matvec is 0, v stays uniform (the update alone would give 0).
  {
    const Index n = 7;
    std::vector<double> Z(n * n, 0.0), v(n, -1.0);
    const auto info = oaaformer::power_iteration_dense(Z.data(), n, v.data());
    OAA_CHECK(info.zero && info.iterations == 1 && !info.converged);
    for (double x : v) OAA_CHECK_NEAR(x, 1.0 / std::sqrt(7.0), 1e-15);
  }
  // 4. All-ones matrix: v_0 is already the eigenvector, so it stops after one matvec.
  {
    const Index n = 16;
    std::vector<double> O(n * n, 1.0), v(n);
    const auto info = oaaformer::power_iteration_dense(O.data(), n, v.data());
    OAA_CHECK(info.converged && info.iterations == 1);
    OAA_CHECK_NEAR(v[3], 0.25 * 16.0 / (16.0 + 1e-6) * 1.0, 1e-15);  // y = 4, |y| = 16
  }
  // 5. Early stop respects tol; max_iters caps the matvecs.
  {
    const Index n = 40;
    const Eigen::MatrixXd A = random_matrix(g, n, 0.0);
    Eigen::VectorXd v(n);
    const auto capped = oaaformer::power_iteration_dense(A.data(), n, v.data(), 2, 0.0);
    OAA_CHECK(capped.iterations == 2 && !capped.converged);
    // the same two steps by hand
    Eigen::VectorXd h = Eigen::VectorXd::Constant(n, 1.0 / std::sqrt(double(n)));
    for (int it = 0; it < 2; ++it) {
      Eigen::VectorXd y = A * h;
      h = y / (y.norm() + 1e-6);
    }
    OAA_CHECK_NEAR((h - v).cwiseAbs().maxCoeff(), 0.0, 1e-14);
  }
  // 6. float storage == double storage of the same values; 1 thread == 2 threads; n = 0 is a no-op.
  {
    const Index n = 600;
    const Eigen::MatrixXd A = random_matrix(g, n, 5.0);
    std::vector<float> Af(n * n);
    Eigen::MatrixXd Ad(n, n);
    for (Index i = 0; i < n * n; ++i) Af[i] = static_cast<float>(A.data()[i]), Ad.data()[i] = Af[i];
    std::vector<double> v1(n), v2(n), vd(n);
    oaaformer::power_iteration_dense(Af.data(), n, v1.data(), 10, 1e-6, 1);
    oaaformer::power_iteration_dense(Af.data(), n, v2.data(), 10, 1e-6, 2);
    oaaformer::power_iteration_dense(Ad.data(), n, vd.data(), 10, 1e-6, 1);
    OAA_CHECK(v1 == v2);
    double diff = 0.0;  // same values; the two storages may sum in a different simd order
    for (Index i = 0; i < n; ++i) diff = std::fmax(diff, std::fabs(v1[i] - vd[i]));
    OAA_CHECK_NEAR(diff, 0.0, 1e-13);
    const auto info = oaaformer::power_iteration_dense(Ad.data(), 0, vd.data());
    OAA_CHECK(info.iterations == 0);
  }
  return oaaformer_test::finish("test_power_iteration");
}

// The FSR SIMD kernels give bit-identical results on every path (scalar, AVX2, AVX-512) and
// match their scalar definitions, including the ragged tails.
#include <cmath>
#include <cstring>
#include <random>
#include <vector>

#include "../src/fsr_kernels.h"
#include "test_util.h"

using oaaformer::Index;
namespace fd = oaaformer::fsr_detail;

namespace {
struct Out {
  std::vector<float> row, row2;
  std::vector<int32_t> idx;
  Index npos = 0;
  std::vector<Index> counts;
  std::vector<uint8_t> flags;
  std::vector<double> dots;
};

Out run_all(const std::vector<float>& P, const std::vector<float>& Q, Index n,
            const std::vector<double>& x) {
  const fd::SoaView c{P.data(), P.data() + n, P.data() + 2 * n,
                      Q.data(), Q.data() + n, Q.data() + 2 * n};
  Out o;
  o.row.resize(n), o.row2.resize(n), o.idx.resize(n), o.flags.resize(n);
  const float pi[3] = {P[3], P[n + 3], P[2 * n + 3]}, qi[3] = {Q[3], Q[n + 3], Q[2 * n + 3]};
  fd::compat_row(pi, qi, c, n, 1.0f / 0.09f, o.row.data());
  o.npos = fd::compat_row_positive(pi, qi, c, n, 1.0f / 0.09f, o.row2.data(), o.idx.data());
  o.idx.resize(o.npos);
  const float Rt[12] = {0.36f, 0.48f, -0.8f, -0.8f, 0.6f,  0.0f,
                        0.48f, 0.64f, 0.6f,  0.1f,  -0.2f, 0.3f};
  for (Index m : {n, n - 1, Index(7), Index(0)})
    o.counts.push_back(fd::count_inliers(Rt, c, m, 0.25f));
  o.counts.push_back(fd::count_inliers(Rt, c, n, 0.25f, o.flags.data()));
  for (Index m : {n, n - 3, Index(15), Index(16), Index(17), Index(1)}) {
    o.dots.push_back(fd::dot16(o.row.data(), x.data(), m));
  }
  return o;
}

bool same(const Out& a, const Out& b) {
  return std::memcmp(a.row.data(), b.row.data(), a.row.size() * sizeof(float)) == 0 &&
         a.row2 == b.row2 && a.idx == b.idx && a.npos == b.npos && a.counts == b.counts &&
         a.flags == b.flags && std::memcmp(a.dots.data(), b.dots.data(), a.dots.size() * 8) == 0;
}
}  // namespace

int main() {
  std::mt19937 g(5);
  std::uniform_real_distribution<float> u(0.0f, 1.0f);
  for (Index n : {Index(37), Index(1000), Index(4099)}) {
    std::vector<float> P(3 * n), Q(3 * n);
    for (Index i = 0; i < 3 * n; ++i) P[i] = u(g), Q[i] = i % 2 ? P[i] + 0.01f * u(g) : u(g);
    std::vector<double> x(n);
    for (auto& v : x) v = u(g);
    OAA_CHECK(fd::force_simd_path("scalar"));
    const Out ref = run_all(P, Q, n, x);
    // the scalar path is the definition
    const float pi[3] = {P[3], P[n + 3], P[2 * n + 3]}, qi[3] = {Q[3], Q[n + 3], Q[2 * n + 3]};
    Index pos = 0, in = 0;
    double lanes[16] = {0.0};
    const float Rt[12] = {0.36f, 0.48f, -0.8f, -0.8f, 0.6f,  0.0f,
                          0.48f, 0.64f, 0.6f,  0.1f,  -0.2f, 0.3f};
    for (Index j = 0; j < n; ++j) {
      const float m = fd::compat_scalar(pi, qi, P[j], P[n + j], P[2 * n + j], Q[j], Q[n + j],
                                        Q[2 * n + j], 1.0f / 0.09f);
      OAA_CHECK(m == ref.row[j] && m >= 0.0f && m <= 1.0f);
      pos += m > 0.0f;
      in +=
          fd::inlier_scalar(Rt, P[j], P[n + j], P[2 * n + j], Q[j], Q[n + j], Q[2 * n + j], 0.25f);
      lanes[j % 16] += static_cast<double>(ref.row[j]) * x[j];
    }
    double dot = 0.0;
    for (double l : lanes) dot += l;
    OAA_CHECK(pos == ref.npos && in == ref.counts[0] && dot == ref.dots[0]);
    OAA_CHECK(ref.row[3] == 1.0f);  // self-compatibility
    int paths = 0;
    for (const char* name : {"avx2", "avx512"}) {
      if (!fd::force_simd_path(name)) continue;
      ++paths;
      OAA_CHECK(std::strcmp(fd::simd_path(), name) == 0);
      OAA_CHECK(same(run_all(P, Q, n, x), ref));
    }
    std::printf("n=%ld: compared %d SIMD path(s) with the scalar path\n", static_cast<long>(n),
                paths);
  }
  return oaaformer_test::finish("test_fsr_kernels");
}

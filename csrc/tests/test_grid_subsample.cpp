// grid_subsample kernel vs a brute-force std::map oracle, plus degenerate and bad inputs.
#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <limits>
#include <random>
#include <unordered_map>
#include <vector>

#include "oaaformer/grid_subsample.h"
#include "test_util.h"

using namespace oaaformer;

namespace {

// Oracle: the official single_grid_subsampling_cpu (grid_subsampling_cpu.cpp) written out
// literally: float32 min corner, origin, nX, nY and indices; its size_t linear key; a
// default-constructed std::unordered_map filled by count / emplace / operator[] in point order,
// float32 sums, barycentre sum * float(1.0 / count), output in the map's iteration order. The one
// liberty: a negative index (-1, the origin an ulp above the minimum) goes through int64 on its
// way to size_t (the official converts the float directly, undefined behaviour that x86 compiles
// to the same wrap).
GridSubsampleResult brute_force(const std::vector<float>& pts, const std::vector<Index>& lens,
                                double voxel_size) {
  struct Sampled {
    int count = 0;
    float x = 0.f, y = 0.f, z = 0.f;
  };
  const float v = static_cast<float>(voxel_size);
  auto to_size = [](float f) { return static_cast<std::size_t>(static_cast<int64_t>(f)); };
  GridSubsampleResult r;
  size_t start = 0;
  for (Index n : lens) {
    if (n == 0) {
      r.lengths.push_back(0);
      continue;
    }
    float lo[3], hi[3];
    for (int d = 0; d < 3; ++d) lo[d] = hi[d] = pts[3 * start + d];
    for (Index i = 0; i < n; ++i)
      for (int d = 0; d < 3; ++d) {
        lo[d] = std::min(lo[d], pts[3 * (start + i) + d]);
        hi[d] = std::max(hi[d], pts[3 * (start + i) + d]);
      }
    const float inv = static_cast<float>(1. / v);
    float origin[3];
    for (int d = 0; d < 3; ++d) origin[d] = std::floor(lo[d] * inv) * v;
    const std::size_t nx = to_size(std::floor((hi[0] - origin[0]) / v)) + 1;
    const std::size_t ny = to_size(std::floor((hi[1] - origin[1]) / v)) + 1;
    std::unordered_map<std::size_t, Sampled> data;
    for (Index i = 0; i < n; ++i) {
      const float* p = &pts[3 * (start + i)];
      const std::size_t ix = to_size(std::floor((p[0] - origin[0]) / v));
      const std::size_t iy = to_size(std::floor((p[1] - origin[1]) / v));
      const std::size_t iz = to_size(std::floor((p[2] - origin[2]) / v));
      const std::size_t key = ix + nx * iy + nx * ny * iz;
      if (!data.count(key)) data.emplace(key, Sampled());
      auto& c = data[key];
      c.count += 1, c.x += p[0], c.y += p[1], c.z += p[2];
    }
    for (auto& kv : data) {
      const float w = static_cast<float>(1.0 / kv.second.count);
      r.points.insert(r.points.end(), {kv.second.x * w, kv.second.y * w, kv.second.z * w});
    }
    r.lengths.push_back(Index(data.size()));
    start += size_t(n);
  }
  return r;
}

// Rows of a (M, 3) buffer in lexicographic order (an order-free comparison).
std::vector<float> sorted_rows(const std::vector<float>& p) {
  std::vector<std::array<float, 3>> rows(p.size() / 3);
  for (size_t i = 0; i < rows.size(); ++i) rows[i] = {p[3 * i], p[3 * i + 1], p[3 * i + 2]};
  std::sort(rows.begin(), rows.end());
  std::vector<float> out;
  for (auto& row : rows) out.insert(out.end(), row.begin(), row.end());
  return out;
}

void check_same(const std::vector<float>& pts, const std::vector<Index>& lens, double v,
                int threads) {
  const auto got = grid_subsample({pts.data(), Index(pts.size() / 3)},
                                  {lens.data(), Index(lens.size())}, v, threads);
  const auto ref = brute_force(pts, lens, v);
  OAA_CHECK(got.lengths == ref.lengths);
  OAA_CHECK(got.points == ref.points);
}

std::vector<float> random_points(std::mt19937& gen, size_t n, float lo, float hi) {
  std::uniform_real_distribution<float> u(lo, hi);
  std::vector<float> p(3 * n);
  for (auto& x : p) x = u(gen);
  return p;
}

}  // namespace

int main() {
  std::mt19937 gen(7);
  // Random batches, several voxel sizes and thread counts (incl. the parallel single-cloud path).
  for (double v : {0.05, 0.3, 2.0}) {
    auto p = random_points(gen, 1500, -3.f, 3.f);
    check_same(p, {700, 0, 800}, v, 1);
    check_same(p, {700, 0, 800}, v, 2);
  }
  {
    auto p = random_points(gen, 70000, 0.f, 4.f);
    check_same(p, {70000}, 0.1, 2);
    check_same(p, {70000}, 0.1, 1);
  }
  // Huge coordinates (~1e4), lattice points on voxel faces, duplicates, one voxel, one point.
  check_same(random_points(gen, 500, 1e4f, 1e4f + 3.f), {500}, 0.1, 2);
  {
    std::vector<float> p;
    std::uniform_int_distribution<int> u(-6, 6);
    for (int i = 0; i < 900; ++i) p.push_back(0.25f * float(u(gen)));
    check_same(p, {150, 150}, 0.25, 2);
    check_same(p, {300}, 0.5, 1);
  }
  // A point on a voxel face goes where the float32 arithmetic puts it: with v = 0.05, 0.35f
  // (7 v, rounded) is (0.35f - 0) / 0.05f = 7 exactly in float32, voxel 7 (the official
  // extension gives these three voxels); floor(p / v) in double (6.99999988) would put it in
  // voxel 6 with 0.3f.
  {
    std::vector<float> p = {0.f, 0.f, 0.f, 0.3f, 0.f, 0.f, 0.35f, 0.f, 0.f};
    const std::vector<Index> l = {3};
    auto r = grid_subsample({p.data(), 3}, {l.data(), 1}, 0.05, 1);
    OAA_CHECK(r.lengths == std::vector<Index>{3});
    OAA_CHECK(sorted_rows(r.points) == sorted_rows(p));  // one point per voxel
    check_same(p, l, 0.05, 1);
  }
  // The origin an ulp above the minimum: with v = 0.1, x_min = 0.9f gives o = floor(0.9f * 10f) *
  // 0.1f = 0.90000004f, so the first point's x index is -1 and the official key wraps it into
  // voxel (nX - 1, iY - 1, iZ) = (3, 8, 9), the second point's: one barycentre of the two (the
  // official extension gives the same two points).
  {
    std::vector<float> p = {0.9f, 0.95f, 0.95f, 1.25f, 0.85f, 0.95f, 1.f, 0.f, 0.f};
    const std::vector<Index> l = {3};
    auto r = grid_subsample({p.data(), 3}, {l.data(), 1}, 0.1, 1);
    OAA_CHECK(r.lengths == std::vector<Index>{2});
    const std::vector<float> want = {1.f,  0.f, 0.f, (0.9f + 1.25f) * 0.5f, (0.95f + 0.85f) * 0.5f,
                                     0.95f};
    OAA_CHECK(sorted_rows(r.points) == sorted_rows(want));
    check_same(p, l, 0.1, 2);
  }
  {
    std::vector<float> p = {0.1f, 0.1f, 0.1f, 0.1f, 0.1f, 0.1f, 0.4f, 0.4f, 0.4f};
    const std::vector<Index> l = {3};
    auto r = grid_subsample({p.data(), 3}, {l.data(), 1}, 1.0, 1);
    OAA_CHECK(r.lengths == std::vector<Index>{1});
    OAA_CHECK_NEAR(r.points[0], 0.2, 1e-6);
  }
  {
    std::vector<float> p = {-0.1f, 2.f, 3.f};
    const std::vector<Index> l = {0, 1, 0};
    auto r = grid_subsample({p.data(), 1}, {l.data(), 3}, 0.5, 2);
    OAA_CHECK((r.lengths == std::vector<Index>{0, 1, 0}));
    OAA_CHECK(r.points == p);
  }
  // Wide coordinate spread: the key range overflows 64 bits and the triple-sort fallback runs.
  // The official size_t key wraps here too (without two of these voxels meeting): the voxels are
  // the official ones, the order ascending (i, j, k), the official key being no order to follow.
  {
    std::vector<float> p = {-4e9f, 0.f, 0.f, 4e9f, 4e9f,  4e9f, 4e9f, 4e9f,
                            4e9f,  0.f, 0.f, 0.f,  -4e9f, -1.f, 0.f};
    const std::vector<Index> l = {5};
    const auto got = grid_subsample({p.data(), 5}, {l.data(), 1}, 1.0, 1),
               ref = brute_force(p, l, 1.0);
    OAA_CHECK(got.lengths == ref.lengths && got.lengths == std::vector<Index>{4});
    OAA_CHECK(got.points == sorted_rows(ref.points));
  }
  // Two voxels whose official keys collide: nX = nY = 2^24 + 1 and (0, 2^17, 0) vs (2^16, 0, 2^16)
  // differ by 2^16 * (nX nY - 2^48 - 2^25 - 1) = 2^64 (mod 2^64). The official merges them into one
  // barycentre; ours keeps five voxels and, the official order being undefined there, lists them
  // ascending (i, j, k).
  {
    const float a = 16777216.f, j17 = 131072.f, k16 = 65536.f;  // 2^24, 2^17, 2^16
    std::vector<float> p = {0.f, 0.f, 0.f, a, 0.f, 0.f, 0.f, a, 0.f, 0.f, j17, 0.f, k16, 0.f, k16};
    const std::vector<Index> l = {5};
    auto r = grid_subsample({p.data(), 5}, {l.data(), 1}, 1.0, 1);
    OAA_CHECK(r.lengths == std::vector<Index>{5});
    OAA_CHECK(r.points == sorted_rows(p));
    OAA_CHECK(brute_force(p, l, 1.0).lengths == std::vector<Index>{4});
  }
  // Empty input.
  {
    auto r = grid_subsample({nullptr, 0}, {nullptr, 0}, 0.1, 2);
    OAA_CHECK(r.points.empty() && r.lengths.empty());
  }

  // Bad input paths.
  std::vector<float> p = {0.f, 0.f, 0.f, 1.f, 1.f, 1.f};
  const std::vector<Index> good = {2}, neg = {-1, 3}, short_sum = {1}, long_sum = {5};
  const PointsView pv{p.data(), 2};
  OAA_CHECK_THROWS(grid_subsample(pv, {good.data(), 1}, 0.0, 1),
                   "voxel_size must be a finite number > 0");
  OAA_CHECK_THROWS(grid_subsample(pv, {good.data(), 1}, -1.0, 1), "voxel_size");
  OAA_CHECK_THROWS(grid_subsample(pv, {good.data(), 1}, std::nan(""), 1), "voxel_size");
  OAA_CHECK_THROWS(grid_subsample(pv, {good.data(), 1}, INFINITY, 1), "voxel_size");
  OAA_CHECK_THROWS(grid_subsample(pv, {neg.data(), 2}, 0.1, 1), "lengths entries must be >= 0");
  OAA_CHECK_THROWS(grid_subsample(pv, {short_sum.data(), 1}, 0.1, 1),
                   "lengths must sum to the rows of points (2), got sum 1");
  OAA_CHECK_THROWS(grid_subsample(pv, {long_sum.data(), 1}, 0.1, 1),
                   "lengths must sum to the rows of points");
  OAA_CHECK_THROWS(grid_subsample({nullptr, 2}, {good.data(), 1}, 0.1, 1), "null pointer");
  std::vector<float> bad = {0.f, std::numeric_limits<float>::quiet_NaN(), 0.f};
  const std::vector<Index> one = {1};
  OAA_CHECK_THROWS(grid_subsample({bad.data(), 1}, {one.data(), 1}, 0.1, 1),
                   "points must have finite coordinates, got nan at row 0, column 1");
  bad[1] = -INFINITY;
  OAA_CHECK_THROWS(grid_subsample({bad.data(), 1}, {one.data(), 1}, 0.1, 1), "finite");
  std::vector<float> huge = {3e38f, 0.f, 0.f};
  OAA_CHECK_THROWS(grid_subsample({huge.data(), 1}, {one.data(), 1}, 1e-30, 2),
                   "voxel_size too small");
  // the voxel size is used as a float32 (as the official extension takes it)
  OAA_CHECK_THROWS(grid_subsample({p.data(), 1}, {one.data(), 1}, 1e-50, 1),
                   "within the float32 range");
  OAA_CHECK_THROWS(grid_subsample({p.data(), 1}, {one.data(), 1}, 1e39, 1),
                   "within the float32 range");
  return oaaformer_test::finish("test_grid_subsample");
}

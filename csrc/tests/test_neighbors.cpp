// radius_neighbors and knn kernels vs brute force (same float32 distance expression), plus
// width rules, padding, ties, thread-count invariance and bad inputs.
#include <algorithm>
#include <cmath>
#include <limits>
#include <random>
#include <utility>
#include <vector>

#include "oaaformer/neighbors.h"
#include "test_util.h"

using namespace oaaformer;

namespace {

struct Batch {
  std::vector<float> pts;
  std::vector<Index> lens;
  PointsView view() const { return {pts.data(), Index(pts.size() / 3)}; }
  LengthsView lv() const { return {lens.data(), Index(lens.size())}; }
};

float sq_dist(const float* a, const float* b) {
  const float dx = a[0] - b[0], dy = a[1] - b[1], dz = a[2] - b[2];
  float r = 0.f;
  r += dx * dx;
  r += dy * dy;
  r += dz * dz;
  return r;
}

// Per query: (d2, global index) of every same-cloud support, sorted.
std::vector<std::vector<std::pair<float, Index>>> all_pairs(const Batch& q, const Batch& s) {
  std::vector<std::vector<std::pair<float, Index>>> rows(q.pts.size() / 3);
  Index qs = 0, ss = 0;
  for (size_t b = 0; b < q.lens.size(); ++b) {
    for (Index i = qs; i < qs + q.lens[b]; ++i) {
      for (Index j = ss; j < ss + s.lens[b]; ++j)
        rows[i].push_back({sq_dist(&q.pts[3 * i], &s.pts[3 * j]), j});
      std::sort(rows[i].begin(), rows[i].end());
    }
    qs += q.lens[b], ss += s.lens[b];
  }
  return rows;
}

NeighborsResult radius_ref(const Batch& q, const Batch& s, double r, Index maxn) {
  auto rows = all_pairs(q, s);
  Index found = 0;
  for (auto& row : rows) {
    row.erase(
        std::remove_if(row.begin(), row.end(), [&](auto& e) { return !(double(e.first) < r * r); }),
        row.end());
    found = std::max(found, Index(row.size()));
  }
  NeighborsResult res;
  res.rows = Index(rows.size());
  res.cols = std::max<Index>(maxn > 0 ? std::min(found, maxn) : found, 1);
  res.indices.assign(size_t(res.rows * res.cols), Index(s.pts.size() / 3));
  for (Index i = 0; i < res.rows; ++i)
    for (Index j = 0; j < std::min<Index>(res.cols, Index(rows[i].size())); ++j)
      res.indices[i * res.cols + j] = rows[i][j].second;
  return res;
}

void check_radius(const Batch& q, const Batch& s, double r, Index maxn) {
  const auto ref = radius_ref(q, s, r, maxn);
  for (int threads : {1, 2}) {
    for (SearchMethod m : {SearchMethod::kAuto, SearchMethod::kTree, SearchMethod::kGrid}) {
      const auto got = radius_neighbors(q.view(), s.view(), q.lv(), s.lv(), r, maxn, threads, m);
      OAA_CHECK(got.rows == ref.rows && got.cols == ref.cols);
      OAA_CHECK(got.indices == ref.indices);
    }
  }
}

void check_knn(const Batch& q, const Batch& s, Index k) {
  const auto rows = all_pairs(q, s);
  const size_t nq = rows.size();
  for (int run = 0; run < 4; ++run) {
    const int threads = 1 + run % 2;
    const SearchMethod m = run < 2 ? SearchMethod::kAuto : SearchMethod::kTree;
    std::vector<Index> idx(nq * size_t(k));
    std::vector<float> d2(nq * size_t(k));
    knn(q.view(), s.view(), q.lv(), s.lv(), k, threads, idx.data(), d2.data(), m);
    bool ok = true;
    for (size_t i = 0; i < nq; ++i)
      for (Index j = 0; j < k; ++j) {
        const bool in = size_t(j) < rows[i].size();
        ok &= idx[i * k + j] == (in ? rows[i][j].second : Index(s.pts.size() / 3));
        ok &= in ? d2[i * k + j] == rows[i][j].first : std::isinf(d2[i * k + j]);
      }
    OAA_CHECK(ok);
  }
}

Batch random_batch(std::mt19937& gen, std::vector<Index> lens, float lo, float hi) {
  Batch b{{}, std::move(lens)};
  Index n = 0;
  for (Index l : b.lens) n += l;
  std::uniform_real_distribution<float> u(lo, hi);
  for (Index i = 0; i < 3 * n; ++i) b.pts.push_back(u(gen));
  return b;
}

Batch lattice_batch(std::mt19937& gen, std::vector<Index> lens) {
  Batch b{{}, std::move(lens)};
  Index n = 0;
  for (Index l : b.lens) n += l;
  std::uniform_int_distribution<int> u(-3, 3);
  for (Index i = 0; i < 3 * n; ++i) b.pts.push_back(0.25f * float(u(gen)));
  return b;
}

}  // namespace

int main() {
  std::mt19937 gen(11);
  {
    const Batch s = random_batch(gen, {400, 0, 300}, -1.f, 1.f);
    const Batch q = random_batch(gen, {300, 50, 0}, -1.f, 1.f);
    for (double r : {0.1, 0.3})
      for (Index m : {Index(0), Index(1), Index(10), Index(200)})
        check_radius(q, s, r, m), check_radius(s, s, r, m);
    for (Index k : {1, 5, 32, 500}) check_knn(q, s, k);
  }
  {  // ties and duplicates, huge coordinates, a single point
    const Batch l = lattice_batch(gen, {200, 150});
    check_radius(l, l, 0.5, 0);
    check_radius(l, l, 0.5, 12);
    check_knn(l, l, 20);
    const Batch h = random_batch(gen, {300}, 1e4f, 1e4f + 1.f);
    check_radius(h, h, 0.2, 16);
    check_knn(h, h, 8);
    const Batch one{{0.5f, 0.5f, 0.5f}, {1}};
    check_radius(one, one, 0.1, 5);
    check_knn(one, one, 3);
  }
  {  // kNN grid fallbacks: a few outliers (brute force) and a far cluster of > 32 (kd-tree)
    Batch s = random_batch(gen, {2000, 500}, 0.f, 2.f);
    Batch q = random_batch(gen, {300, 100}, 0.f, 2.f);
    q.pts.insert(q.pts.begin(), {9.f, 9.f, 9.f, -4.f, 1.f, 1.f});
    q.lens[0] += 2;
    const Batch far = random_batch(gen, {50}, 30.f, 31.f);
    q.pts.insert(q.pts.end(), far.pts.begin(), far.pts.end());
    q.lens[1] += 50;
    for (Index k : {1, 16, 600}) check_knn(q, s, k);
    check_radius(q, s, 0.1, 16);
  }
  {  // strict radius: 6 lattice neighbours at exactly 0.25 are excluded
    Batch g;
    for (int x = 0; x < 3; ++x)
      for (int y = 0; y < 3; ++y)
        for (int z = 0; z < 3; ++z) g.pts.insert(g.pts.end(), {0.25f * x, 0.25f * y, 0.25f * z});
    g.lens = {27};
    const Batch c{{0.25f, 0.25f, 0.25f}, {1}};
    auto r = radius_neighbors(c.view(), g.view(), c.lv(), g.lv(), 0.25, 0, 1);
    OAA_CHECK(r.cols == 1 && r.indices == std::vector<Index>{13});
    r = radius_neighbors(c.view(), g.view(), c.lv(), g.lv(), 0.26, 0, 1);
    OAA_CHECK((r.indices == std::vector<Index>{13, 4, 10, 12, 14, 16, 22}));
  }
  {  // empty support cloud, no queries, nothing found
    const Batch q = random_batch(gen, {3}, 0.f, 1.f);
    const Batch empty{{}, {0}};
    auto r = radius_neighbors(q.view(), empty.view(), q.lv(), empty.lv(), 1.0, 4, 2);
    OAA_CHECK(r.cols == 1 && (r.indices == std::vector<Index>{0, 0, 0}));
    r = radius_neighbors(empty.view(), q.view(), empty.lv(), q.lv(), 1.0, 4, 2);
    OAA_CHECK(r.rows == 0 && r.cols == 1 && r.indices.empty());
    const Batch far{{50.f, 50.f, 50.f}, {1}};
    r = radius_neighbors(far.view(), q.view(), far.lv(), q.lv(), 1.0, 0, 1);
    OAA_CHECK(r.cols == 1 && r.indices == std::vector<Index>{3});
    std::vector<Index> idx(3 * 2);
    std::vector<float> d2(3 * 2);
    knn(q.view(), empty.view(), q.lv(), empty.lv(), 2, 1, idx.data(), d2.data());
    OAA_CHECK(idx == std::vector<Index>(6, 0) && std::isinf(d2[5]));
  }
  {  // larger run with several threads (dynamic scheduling must not change anything)
    const Batch s = random_batch(gen, {20000}, 0.f, 1.f);
    const Batch q = random_batch(gen, {5000}, 0.f, 1.f);
    const auto a = radius_neighbors(q.view(), s.view(), q.lv(), s.lv(), 0.05, 40, 1);
    const auto b = radius_neighbors(q.view(), s.view(), q.lv(), s.lv(), 0.05, 40, 2);
    const auto c = radius_neighbors(q.view(), s.view(), q.lv(), s.lv(), 0.05, 40, 0);
    OAA_CHECK(a.indices == b.indices && a.indices == c.indices);
  }

  // Bad input paths.
  const Batch s = random_batch(gen, {4}, 0.f, 1.f);
  const std::vector<Index> two = {2, 2}, neg = {-1, 5}, wrong = {3};
  const LengthsView lv2{two.data(), 2}, lvneg{neg.data(), 2}, lvwrong{wrong.data(), 1};
  std::vector<Index> oi(8);
  std::vector<float> od(8);
  OAA_CHECK_THROWS(radius_neighbors(s.view(), s.view(), s.lv(), s.lv(), 0.0, 4, 1),
                   "radius must be a finite number > 0");
  OAA_CHECK_THROWS(radius_neighbors(s.view(), s.view(), s.lv(), s.lv(), -2.0, 4, 1), "radius");
  OAA_CHECK_THROWS(radius_neighbors(s.view(), s.view(), s.lv(), s.lv(), std::nan(""), 4, 1),
                   "radius");
  OAA_CHECK_THROWS(radius_neighbors(s.view(), s.view(), s.lv(), s.lv(), 1e300, 4, 1),
                   "radius must be < ");
  OAA_CHECK_THROWS(radius_neighbors(s.view(), s.view(), s.lv(), lv2, 0.1, 4, 1),
                   "must describe the same number of clouds");
  OAA_CHECK_THROWS(radius_neighbors(s.view(), s.view(), lvneg, lv2, 0.1, 4, 1),
                   "query_lengths entries must be >= 0");
  OAA_CHECK_THROWS(radius_neighbors(s.view(), s.view(), s.lv(), lvwrong, 0.1, 4, 1),
                   "support_lengths must sum to the rows of supports (4)");
  OAA_CHECK_THROWS(knn(s.view(), s.view(), s.lv(), s.lv(), 0, 1, oi.data(), od.data()),
                   "k must be >= 1");
  OAA_CHECK_THROWS(knn(s.view(), s.view(), lv2, s.lv(), 2, 1, oi.data(), od.data()),
                   "must describe the same number of clouds");
  OAA_CHECK_THROWS(knn(s.view(), s.view(), s.lv(), s.lv(), 2, 1, nullptr, nullptr),
                   "output buffers");
  Batch nan = s;
  nan.pts[7] = std::numeric_limits<float>::quiet_NaN();
  OAA_CHECK_THROWS(radius_neighbors(nan.view(), s.view(), s.lv(), s.lv(), 0.1, 4, 1),
                   "queries must have finite coordinates");
  OAA_CHECK_THROWS(knn(s.view(), nan.view(), s.lv(), s.lv(), 2, 1, oi.data(), od.data()),
                   "supports must have finite coordinates");
  Batch huge = s;
  huge.pts[0] = 1e20f;
  OAA_CHECK_THROWS(knn(s.view(), huge.view(), s.lv(), s.lv(), 2, 1, oi.data(), od.data()),
                   "|x| <= 1e+18");
  return oaaformer_test::finish("test_neighbors");
}

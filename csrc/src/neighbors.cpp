#include "oaaformer/neighbors.h"

#include <algorithm>
#include <cfloat>
#include <cmath>
#include <cstring>
#include <limits>
#include <memory>
#include <stdexcept>
#include <string>

#include "nanoflann.hpp"
#include "oaaformer/fast_math.h"
#include "oaaformer/parallel.h"
#include "oaaformer/validate.h"

namespace oaaformer {

namespace {

constexpr size_t kLeafSize = 10;  // kd-tree leaf size

// d2 = (dx*dx + dy*dy) + dz*dz in float32 with d = q - s: nanoflann's L2_Simple_Adaptor computes
// the same ((0 + dx*dx) + dy*dy) + dz*dz, so tree and grid paths agree bit for bit.
inline float squared_distance(const float* q, const float* s) {
  const float dx = q[0] - s[0], dy = q[1] - s[1], dz = q[2] - s[2];
  return (dx * dx + dy * dy) + dz * dz;
}

// nanoflann prunes with float lower bounds and skips leaf points with d2 >= worstDist(), so
// the bound it sees is loosened by a few ulps; the exact test happens in add(). This keeps
// boundary points and equal-distance ties (resolved by index) from being pruned away.
inline float loosen(float w) { return w + w * 1e-5f + FLT_MIN; }

// The float t with (double)d < r2  <=>  d < t for every float d: the smallest float whose
// value is >= r2 (lets the grid filter candidates in float without changing the semantics).
// The next float above a finite d >= 0 (std::nextafter without the libm call).
inline float next_up(float d) {
  uint32_t bits;
  std::memcpy(&bits, &d, sizeof bits);
  if (d == 0.f) bits = 0;  // -0 steps like +0, to the smallest subnormal
  ++bits;
  std::memcpy(&d, &bits, sizeof d);
  return d;
}

inline float float_threshold(double r2) {
  const float f = float(r2);
  return double(f) < r2 ? std::nextafter(f, std::numeric_limits<float>::infinity()) : f;
}

// Ascending sort of a short key list: insertion sort (the usual neighbour counts are < 64),
// std::sort beyond.
inline void sort_keys(uint64_t* keys, size_t n) {
  if (n > 64) {
    std::sort(keys, keys + n);
    return;
  }
  for (size_t i = 1; i < n; ++i) {
    const uint64_t key = keys[i];
    size_t j = i;
    for (; j > 0 && keys[j - 1] > key; --j) keys[j] = keys[j - 1];
    keys[j] = key;
  }
}

// The `cap` nearest supports with (double)d2 < r2, ordered by (d2, input index). Each candidate
// is one uint64 key (float bits of d2 << 32 | index): d2 >= 0, so integer order is exactly
// (d2, index) order. Keys are appended unsorted until the set is full (most radius queries never
// fill it), then kept sorted by insertion. Storage is owned by the caller (one buffer per
// thread, reused for every query: no allocation per query).
class BoundedTopK {
 public:
  BoundedTopK(uint64_t* keys, size_t cap, double r2)
      : keys_(keys),
        cap_(cap),
        r2_(r2),
        r2_loose_(std::isinf(r2) ? std::numeric_limits<float>::infinity() : loosen(float(r2))),
        r2_threshold_(std::isinf(r2) ? std::numeric_limits<float>::infinity()
                                     : float_threshold(r2)) {}
  void reset() { count_ = 0, bound_ = r2_loose_, threshold_ = r2_threshold_; }
  size_t size() const { return count_; }
  float bound() const { return bound_; }  // loosened: only for pruning
  // Candidates with d < threshold() may enter (exact: within the radius and not behind the
  // current k-th, ties included); the grid scan filters with it before add_within().
  float threshold() const { return threshold_; }
  void add(float d, uint32_t i) {
    if (double(d) < r2_) add_within(d, i);
  }
  // add() for a candidate already known to satisfy (double)d < r2.
  void add_within(float d, uint32_t i) {
    const uint64_t key = pack(d, i);
    if (count_ < cap_) {
      keys_[count_++] = key;
      if (count_ == cap_) {
        sort_keys(keys_, cap_);
        update_bounds();
      }
      return;
    }
    if (key >= keys_[cap_ - 1]) return;
    size_t at = cap_ - 1;
    while (at > 0 && keys_[at - 1] > key) {
      keys_[at] = keys_[at - 1];
      --at;
    }
    keys_[at] = key;
    update_bounds();
  }
  // Sorts a set that never filled; call once per query before reading.
  void finish() {
    if (count_ < cap_) sort_keys(keys_, count_);
  }
  uint32_t index(size_t j) const { return uint32_t(keys_[j]); }
  float distance(size_t j) const {
    const uint32_t bits = uint32_t(keys_[j] >> 32);
    float d;
    std::memcpy(&d, &bits, sizeof d);
    return d;
  }

 private:
  void update_bounds() {
    const float worst = distance(cap_ - 1);
    bound_ = loosen(worst);
    threshold_ = std::min(r2_threshold_, next_up(worst));
  }
  static uint64_t pack(float d, uint32_t i) {
    uint32_t bits;
    std::memcpy(&bits, &d, sizeof bits);
    return (uint64_t(bits) << 32) | i;
  }
  uint64_t* keys_;
  size_t cap_;
  size_t count_ = 0;
  double r2_;
  float r2_loose_;
  float r2_threshold_;
  float bound_ = 0.f;
  float threshold_ = 0.f;
};

// Counts supports with (double)d2 < r2 (first pass of an unbounded radius search).
class RadiusCounter {
 public:
  explicit RadiusCounter(double r2)
      : r2_(r2), bound_(loosen(float(r2))), threshold_(float_threshold(r2)) {}
  void reset() { count_ = 0; }
  size_t size() const { return count_; }
  float bound() const { return bound_; }
  float threshold() const { return threshold_; }
  void add(float d, uint32_t) { count_ += double(d) < r2_; }
  void add_within(float, uint32_t) { ++count_; }

 private:
  size_t count_ = 0;
  double r2_;
  float bound_;
  float threshold_;
};

// nanoflann dataset adaptor over one cloud stored row-major.
struct CloudAdaptor {
  const float* pts = nullptr;
  size_t n = 0;
  size_t kdtree_get_point_count() const { return n; }
  float kdtree_get_pt(uint32_t i, size_t d) const { return pts[3 * size_t(i) + d]; }
  template <class BBox>
  bool kdtree_get_bbox(BBox&) const {
    return false;
  }
};
using Metric = nanoflann::L2_Simple_Adaptor<float, CloudAdaptor, float, uint32_t>;
using Tree = nanoflann::KDTreeSingleIndexAdaptor<Metric, CloudAdaptor, 3, uint32_t>;

// nanoflann result-set interface over our result sets; maps tree positions to input indices.
template <class Result>
struct TreeSink {
  Result& result;
  const uint32_t* ids;
  float worstDist() const { return result.bound(); }
  bool full() const { return true; }
  bool addPoint(float d, uint32_t pos) {
    result.add(d, ids[pos]);
    return true;
  }
};

// Grid index over one cloud: a dense grid of cubic cells of edge c, points sorted by cell
// (z fastest, SoA). A query scans the 27 cells around its own cell; a z-run of 3 cells is one
// contiguous range, so that is 9 ranges. Radius search uses c = 1.001 * radius: every support
// with d2 < radius^2 then lies in those cells (the 0.1 % margin covers float rounding of d2
// and of p / c; keys are bounded by 2^36, so p / c is exact to ~1e-5 cells). kNN picks c from
// the density and accepts the block's k nearest only when block_clearance() proves that no
// point outside the block can be as near; otherwise that query goes to the kd-tree.
class CellGrid {
 public:
  // Cell layout for edge c: key range and cell count. False when keys exceed 2^36 or the dense
  // array would have more than min(8n + 2^20, 2^32 - 1) cells.
  bool layout(const float* pts, size_t n, double c) {
    c_ = c;
    double lo[3] = {HUGE_VAL, HUGE_VAL, HUGE_VAL}, hi[3] = {-HUGE_VAL, -HUGE_VAL, -HUGE_VAL};
    for (size_t i = 0; i < n; ++i) {
      for (int k = 0; k < 3; ++k) {
        const double key = floor_exact(double(pts[3 * i + k]) / c_);
        lo[k] = std::min(lo[k], key), hi[k] = std::max(hi[k], key);
      }
    }
    double cells = 1.0;
    for (int k = 0; k < 3; ++k) {
      if (!(std::fabs(lo[k]) < kMaxKey && std::fabs(hi[k]) < kMaxKey)) return false;
      lo_[k] = lo[k];
      ext_[k] = int64_t(hi[k] - lo[k]) + 1;
      cells *= double(ext_[k]);
    }
    return n > 0 && cells <= 8.0 * double(n) + double(1 << 20) && cells < 4294967295.0;
  }

  // Counts points per cell (after layout()); returns the number of occupied cells.
  size_t count(const float* pts, size_t n, std::vector<uint32_t>& cell) {
    const size_t ncells = size_t(ext_[0] * ext_[1] * ext_[2]);
    cell.resize(n);
    start_.assign(ncells + 1, 0);
    for (size_t i = 0; i < n; ++i) {
      size_t key = 0;
      for (int k = 0; k < 3; ++k) {
        key = key * size_t(ext_[k]) + size_t(floor_exact(double(pts[3 * i + k]) / c_) - lo_[k]);
      }
      cell[i] = uint32_t(key);
      ++start_[key + 1];
    }
    size_t occupied = 0;
    for (size_t k = 1; k <= ncells; ++k) occupied += start_[k] != 0;
    return occupied;
  }

  // Builds with edge c. False (unusable) when layout() fails or cells hold more than
  // max_mean_occupancy points on average.
  bool build(const float* pts, size_t n, double c, double max_mean_occupancy) {
    if (!layout(pts, n, c)) return false;
    std::vector<uint32_t> cell;
    const size_t occupied = count(pts, n, cell);
    if (double(n) > max_mean_occupancy * double(occupied)) return false;
    const size_t ncells = start_.size() - 1;
    for (size_t k = 1; k <= ncells; ++k) start_[k] += start_[k - 1];
    // Stable counting-sort scatter: within a cell, input order.
    std::vector<uint32_t> next(start_.begin(), start_.end() - 1);
    for (auto& v : xyz_) v.resize(n);
    ids_.resize(n);
    for (size_t i = 0; i < n; ++i) {
      const uint32_t at = next[cell[i]]++;
      for (int k = 0; k < 3; ++k) xyz_[k][at] = pts[3 * i + k];
      ids_[at] = uint32_t(i);
    }
    return true;
  }

  const std::vector<uint32_t>& ids() const { return ids_; }  // input index per sorted slot

  // Feeds every point of the block of (2R+1)^3 cells around q's cell to result (the centre
  // column first, so a kNN set fills with near points early and later candidates are filtered
  // cheaply).
  template <class Result>
  void search(const float* q, Result& result, int R = 1) const {
    int64_t a[3], b[3], centre[2];
    for (int k = 0; k < 3; ++k) {
      const double key = floor_exact(double(q[k]) / c_) - lo_[k];  // may be far out of range
      const double first = std::max(key - R, 0.0), last = std::min(key + R, double(ext_[k] - 1));
      if (!(first <= last)) return;  // no cell of this axis within reach
      a[k] = int64_t(first), b[k] = int64_t(last);
      if (k < 2) centre[k] = int64_t(std::min(std::max(key, first), last));
    }
    scan_column(q, centre[0], centre[1], a[2], b[2], result);
    for (int64_t x = a[0]; x <= b[0]; ++x) {
      for (int64_t y = a[1]; y <= b[1]; ++y) {
        if (x != centre[0] || y != centre[1]) scan_column(q, x, y, a[2], b[2], result);
      }
    }
  }

  // A lower bound of the distance from q to every point outside its block of (2R+1)^3 cells
  // (+inf when the block covers the whole grid). The slack covers the rounding of p / c.
  double block_clearance(const float* q, int R = 1) const {
    double m = HUGE_VAL;
    for (int k = 0; k < 3; ++k) {
      const double key = floor_exact(double(q[k]) / c_) - lo_[k];
      if (key - R > 0.0) m = std::min(m, double(q[k]) - (lo_[k] + key - R) * c_);
      if (key + R < double(ext_[k] - 1))
        m = std::min(m, (lo_[k] + key + R + 1.0) * c_ - double(q[k]));
    }
    return std::isinf(m) ? m : m - 2e-5 * c_;
  }

  template <class Result>
  void scan_all(const float* q, Result& result) const {
    scan(q, 0, uint32_t(ids_.size()), result);
  }

 private:
  template <class Result>
  void scan_column(const float* q, int64_t x, int64_t y, int64_t z0, int64_t z1,
                   Result& result) const {
    const size_t row = size_t((x * ext_[1] + y) * ext_[2]);
    scan(q, start_[row + size_t(z0)], start_[row + size_t(z1) + 1], result);
  }

  // Candidates [begin, end): distances in a vectorisable loop over the SoA arrays, then a
  // branch-free compaction of those below result.threshold(), then the (rarer) insertions.
  template <class Result>
  void scan(const float* q, uint32_t begin, uint32_t end, Result& result) const {
    constexpr uint32_t kChunk = 64;
    float d2[kChunk];
    uint32_t hit[kChunk];
    const float* xs = xyz_[0].data();
    const float* ys = xyz_[1].data();
    const float* zs = xyz_[2].data();
    for (uint32_t j0 = begin; j0 < end; j0 += kChunk) {
      const uint32_t m = std::min(kChunk, end - j0);
      for (uint32_t t = 0; t < m; ++t) {
        const float dx = q[0] - xs[j0 + t], dy = q[1] - ys[j0 + t], dz = q[2] - zs[j0 + t];
        d2[t] = (dx * dx + dy * dy) + dz * dz;  // == squared_distance()
      }
      const float threshold = result.threshold();
      uint32_t h = 0;
      for (uint32_t t = 0; t < m; ++t) {
        hit[h] = t;
        h += d2[t] < threshold;
      }
      for (uint32_t t = 0; t < h; ++t) {
        if (d2[hit[t]] < result.threshold()) result.add_within(d2[hit[t]], ids_[j0 + hit[t]]);
      }
    }
  }

  static constexpr double kMaxKey = 68719476736.0;  // 2^36
  double c_ = 1.0;
  double lo_[3] = {0, 0, 0};
  int64_t ext_[3] = {1, 1, 1};
  std::vector<uint32_t> start_;  // (cells + 1,) prefix counts
  std::vector<float> xyz_[3];    // (n,) per axis, sorted by cell
  std::vector<uint32_t> ids_;
};

// Cell edge for kNN on one cloud: about k/3 points per occupied cell, so that the k nearest
// usually lie well inside the 27-cell block. Starts from the bounding-box density and corrects
// once with the measured occupancy (assuming surface-like data: occupancy ~ c^2). 0 = no grid.
double knn_cell_size(const float* pts, size_t n, Index k) {
  if (n < 64) return 0.0;
  float lo[3] = {pts[0], pts[1], pts[2]}, hi[3] = {pts[0], pts[1], pts[2]};
  for (size_t i = 1; i < n; ++i) {
    for (int d = 0; d < 3; ++d)
      lo[d] = std::min(lo[d], pts[3 * i + d]), hi[d] = std::max(hi[d], pts[3 * i + d]);
  }
  const double ext =
      std::max({double(hi[0]) - lo[0], double(hi[1]) - lo[1], double(hi[2]) - lo[2]});
  if (!(ext > 0.0)) return 0.0;
  double vol = 1.0;
  for (int d = 0; d < 3; ++d) vol *= std::max(double(hi[d]) - lo[d], 1e-3 * ext);
  const double target = std::max(1.0, double(k) / 3.0);
  const double c0 = std::cbrt(vol * target / double(n));
  CellGrid probe;
  std::vector<uint32_t> cell;
  if (!probe.layout(pts, n, c0)) return 0.0;
  const double occupancy = double(n) / double(probe.count(pts, n, cell));
  return c0 * std::min(4.0, std::max(0.25, std::sqrt(target / occupancy)));
}

// The search structure of one support cloud: a CellGrid (when it suits the cloud) and/or a
// nanoflann kd-tree (leaf size 10) over the cloud copied in leaf order (contiguous leaf scans;
// `ids` maps a tree position back to the input index). For kNN the tree is built only when
// some query cannot be answered exactly from the grid.
struct CloudIndex {
  const float* pts = nullptr;
  size_t n = 0;
  CellGrid grid;
  bool use_grid = false;
  CloudAdaptor adaptor;
  std::vector<float> sorted;
  std::vector<uint32_t> ids;
  std::unique_ptr<Tree> tree;

  void build_radius(const float* p, size_t count, double radius, SearchMethod method) {
    pts = p, n = count;
    if (n == 0) return;
    if (method != SearchMethod::kTree) {
      use_grid =
          grid.build(pts, n, radius * 1.001, method == SearchMethod::kGrid ? HUGE_VAL : 24.0);
    }
    if (!use_grid) build_tree();
  }

  void build_knn(const float* p, size_t count, Index k, SearchMethod method) {
    pts = p, n = count;
    if (n == 0) return;
    const double c = method == SearchMethod::kTree ? 0.0 : knn_cell_size(pts, n, k);
    use_grid = c > 0.0 && grid.build(pts, n, c, HUGE_VAL);
    if (!use_grid) build_tree();
  }

  void build_tree() {
    if (tree || n == 0) return;
    adaptor.pts = pts;
    adaptor.n = n;
    tree = std::make_unique<Tree>(3, adaptor, nanoflann::KDTreeSingleIndexAdaptorParams(kLeafSize));
    ids = tree->vAcc;
    sorted.resize(3 * n);
    for (size_t j = 0; j < n; ++j) {
      std::copy(pts + 3 * size_t(ids[j]), pts + 3 * size_t(ids[j]) + 3, &sorted[3 * j]);
      tree->vAcc[j] = uint32_t(j);
    }
    adaptor.pts = sorted.data();  // the tree reads points through this adaptor
  }

  // Input index of the j-th point in storage order (spatially coherent).
  uint32_t slot(size_t j) const { return use_grid ? grid.ids()[j] : ids[j]; }

  template <class Result>
  void tree_search(const float* q, Result& result) const {
    TreeSink<Result> sink{result, ids.data()};
    tree->findNeighbors(sink, q, nanoflann::SearchParams(32, 0.0f, false));
  }

  // Every point of the cloud (grid only): the exact answer for a few stray queries, cheaper
  // than building a tree for them.
  template <class Result>
  void scan_all(const float* q, Result& result) const {
    grid.scan_all(q, result);
  }

  // Radius search (exact on either structure).
  template <class Result>
  void search(const float* q, Result& result) const {
    if (use_grid) {
      grid.search(q, result);
    } else if (tree) {
      tree_search(q, result);
    }
  }

  // kNN with `cap` = min(k, cloud size) slots. False when the grid's answer is not provably
  // exact (the caller then asks the tree).
  bool knn_search(const float* q, BoundedTopK& result, size_t cap) const {
    if (n == 0) return true;
    if (!use_grid) {
      tree_search(q, result);
      return true;
    }
    // Blocks of 3^3, 5^3, 7^3 cells; beyond that (outliers, queries far from the cloud) the
    // caller uses the kd-tree.
    for (int R = 1; R <= 3; ++R) {
      if (R > 1) result.reset();
      grid.search(q, result, R);
      const double m = grid.block_clearance(q, R);
      if (std::isinf(m)) return true;  // the block holds every point of the cloud
      if (result.size() == cap) {
        const double kth = result.distance(cap - 1);  // sorted once full
        if (m > 0.0 && kth * (1.0 + 1e-5) < m * m) return true;
      }
    }
    return false;
  }
};

// One index per support cloud, built once and shared by every query of that cloud; several
// clouds build in parallel (each build is deterministic).
struct Forest {
  std::vector<std::unique_ptr<CloudIndex>> clouds;
  Index max_cloud = 0;
};

// radius > 0: radius-search indexes; else kNN indexes for k.
void build_forest(Forest& f, PointsView supports, const std::vector<Index>& offsets, int threads,
                  double radius, Index k, SearchMethod method) {
  const Index B = Index(offsets.size()) - 1;
  f.clouds.resize(size_t(B));
  for (Index b = 0; b < B; ++b) {
    f.clouds[b] = std::make_unique<CloudIndex>();
    f.max_cloud = std::max(f.max_cloud, offsets[b + 1] - offsets[b]);
  }
#pragma omp parallel for num_threads(threads) if (threads > 1 && B > 1) schedule(dynamic, 1)
  for (Index b = 0; b < B; ++b) {
    const float* p = supports.row(offsets[b]);
    const size_t n = size_t(offsets[b + 1] - offsets[b]);
    if (radius > 0.0) {
      f.clouds[b]->build_radius(p, n, radius, method);
    } else {
      f.clouds[b]->build_knn(p, n, k, method);
    }
  }
}

// Processing order of the queries. Queries that are the supports themselves run in storage
// order (neighbouring queries touch the same cells/leaves: fewer cache misses). The order only
// changes speed: every query is computed on its own.
std::vector<Index> query_order(PointsView queries, PointsView supports, LengthsView ql,
                               LengthsView sl, const std::vector<Index>& qoff, const Forest& f) {
  std::vector<Index> order(size_t(queries.rows));
  bool same = queries.data == supports.data && queries.rows == supports.rows;
  for (Index b = 0; same && b < ql.size; ++b) same = ql[b] == sl[b];
  for (Index i = 0; i < queries.rows; ++i) order[i] = i;
  if (!same) return order;
  for (Index b = 0; b < ql.size; ++b) {
    for (Index j = 0; j < ql[b]; ++j)
      order[qoff[b] + j] = qoff[b] + Index(f.clouds[b]->slot(size_t(j)));
  }
  return order;
}

// Cloud of query i: the b with qoff[b] <= i < qoff[b+1] (skips empty clouds).
inline Index cloud_of(const std::vector<Index>& qoff, Index i) {
  return Index(std::upper_bound(qoff.begin(), qoff.end(), i) - qoff.begin()) - 1;
}

void check_cloud_sizes(const char* func, const char* arg, LengthsView l) {
  for (Index b = 0; b < l.size; ++b) {
    if (l[b] >= Index(std::numeric_limits<uint32_t>::max())) {
      throw std::invalid_argument(std::string(func) + ": " + arg +
                                  " entries must be < 2^32 - 1, got " + std::to_string(l[b]) +
                                  " at index " + std::to_string(b));
    }
  }
}

// Per-cloud start offsets of the query and support batches.
struct BatchOffsets {
  std::vector<Index> queries, supports;
};

// The input checks both searches share (coordinates, lengths, batch sizes, cloud sizes).
BatchOffsets check_search_inputs(const char* func, PointsView queries, PointsView supports,
                                 LengthsView query_lengths, LengthsView support_lengths) {
  check_points(func, "queries", queries, kMaxNeighborCoordinate);
  check_points(func, "supports", supports, kMaxNeighborCoordinate);
  BatchOffsets off;
  off.queries = check_lengths(func, "query_lengths", query_lengths, queries.rows, "queries");
  off.supports = check_lengths(func, "support_lengths", support_lengths, supports.rows, "supports");
  check_same_batch(func, "query_lengths", query_lengths, "support_lengths", support_lengths);
  check_cloud_sizes(func, "support_lengths", support_lengths);
  return off;
}

// Largest number of supports with d2 < r2 over all queries.
Index max_radius_count(PointsView queries, const Forest& f, const std::vector<Index>& order,
                       const std::vector<Index>& qoff, double r2, int threads) {
  Index max_count = 0;
  const Index nq = queries.rows;
#pragma omp parallel num_threads(threads) if (threads > 1 && nq > 256) reduction(max : max_count)
  {
    RadiusCounter counter(r2);
#pragma omp for schedule(dynamic, 256)
    for (Index pos = 0; pos < nq; ++pos) {
      const Index i = order[pos];
      counter.reset();
      f.clouds[cloud_of(qoff, i)]->search(queries.row(i), counter);
      max_count = std::max(max_count, Index(counter.size()));
    }
  }
  return max_count;
}

// Fills out[i*cap ..] with the `cap` nearest supports of every query within r2 (padding Ns)
// and returns the largest row count.
Index bounded_search(PointsView queries, const Forest& f, const std::vector<Index>& order,
                     const std::vector<Index>& qoff, const std::vector<Index>& soff, size_t cap,
                     double r2, int threads, Index pad, Index* out) {
  Index max_count = 0;
  const Index nq = queries.rows;
#pragma omp parallel num_threads(threads) if (threads > 1 && nq > 256) reduction(max : max_count)
  {
    std::vector<uint64_t> keys(cap);
    BoundedTopK result(keys.data(), cap, r2);
#pragma omp for schedule(dynamic, 256)
    for (Index pos = 0; pos < nq; ++pos) {
      const Index i = order[pos];
      const Index b = cloud_of(qoff, i);
      result.reset();
      f.clouds[b]->search(queries.row(i), result);
      result.finish();
      const size_t c = result.size();
      Index* row = out + size_t(i) * cap;
      for (size_t j = 0; j < c; ++j) row[j] = soff[b] + Index(result.index(j));
      for (size_t j = c; j < cap; ++j) row[j] = pad;
      max_count = std::max(max_count, Index(c));
    }
  }
  return max_count;
}

}  // namespace

NeighborsResult radius_neighbors(PointsView queries, PointsView supports, LengthsView query_lengths,
                                 LengthsView support_lengths, double radius, Index max_neighbors,
                                 int num_threads, SearchMethod method) {
  constexpr const char* kFunc = "radius_neighbors";
  check_positive_finite(kFunc, "radius", radius);
  const BatchOffsets offsets =
      check_search_inputs(kFunc, queries, supports, query_lengths, support_lengths);
  const std::vector<Index>& qoff = offsets.queries;
  const std::vector<Index>& soff = offsets.supports;
  const double r2 = radius * radius;
  if (!(double(float(r2)) <= double(std::numeric_limits<float>::max()))) {
    throw std::invalid_argument(std::string(kFunc) +
                                ": radius must be < 1.8e19 (radius^2 must fit in float32), got " +
                                std::to_string(radius));
  }
  const int threads = resolve_threads(num_threads);
  const Index nq = queries.rows, pad = supports.rows;

  NeighborsResult res;
  res.rows = nq;
  res.cols = 1;
  if (nq == 0) return res;
  Forest forest;
  build_forest(forest, supports, soff, threads, radius, 0, method);
  const auto order = query_order(queries, supports, query_lengths, support_lengths, qoff, forest);

  // Width cap: no query can have more neighbours than its cloud has supports. When the cap is
  // large (or absent) a counting pass finds the real width first, so the result buffer is
  // never larger than (Nq, K).
  size_t cap = size_t(std::max<Index>(forest.max_cloud, 1));
  if (max_neighbors > 0) cap = std::min(cap, size_t(max_neighbors));
  if (max_neighbors <= 0 || cap > 128) {
    const Index found = max_radius_count(queries, forest, order, qoff, r2, threads);
    cap = std::min(cap, size_t(std::max<Index>(found, 1)));
  }

  res.indices.resize(size_t(nq) * cap);
  const Index found =
      bounded_search(queries, forest, order, qoff, soff, cap, r2, threads, pad, res.indices.data());
  const size_t cols = size_t(std::max<Index>(found, 1));
  if (cols < cap) {
    // Shrink rows in place to the width actually used (row i moves left; sequential is safe).
    for (Index i = 1; i < nq; ++i) {
      std::copy(res.indices.begin() + size_t(i) * cap, res.indices.begin() + size_t(i) * cap + cols,
                res.indices.begin() + size_t(i) * cols);
    }
    res.indices.resize(size_t(nq) * cols);
  }
  res.cols = Index(cols);
  return res;
}

void knn(PointsView queries, PointsView supports, LengthsView query_lengths,
         LengthsView support_lengths, Index k, int num_threads, Index* out_indices,
         float* out_sq_distances, SearchMethod method) {
  constexpr const char* kFunc = "knn";
  if (k < 1)
    throw std::invalid_argument(std::string(kFunc) + ": k must be >= 1, got " + std::to_string(k));
  const BatchOffsets offsets =
      check_search_inputs(kFunc, queries, supports, query_lengths, support_lengths);
  const std::vector<Index>& qoff = offsets.queries;
  const std::vector<Index>& soff = offsets.supports;
  const int threads = resolve_threads(num_threads);
  const Index nq = queries.rows, pad = supports.rows;
  if (nq == 0) return;
  if (out_indices == nullptr || out_sq_distances == nullptr) {
    throw std::invalid_argument(std::string(kFunc) +
                                ": output buffers must be allocated, got null");
  }
  Forest forest;
  build_forest(forest, supports, soff, threads, 0.0, k, method);
  const auto order = query_order(queries, supports, query_lengths, support_lengths, qoff, forest);
  const size_t kk = size_t(k);
  const size_t cap = std::min(kk, size_t(std::max<Index>(forest.max_cloud, 1)));
  const float inf = std::numeric_limits<float>::infinity();
  const double unbounded = std::numeric_limits<double>::infinity();

  // Row i: the nearest min(k, n_b) supports of query i, then padding (Ns, +inf).
  auto write_row = [&](Index i, Index b, const BoundedTopK& result) {
    const size_t c = result.size();
    Index* row = out_indices + size_t(i) * kk;
    float* drow = out_sq_distances + size_t(i) * kk;
    for (size_t j = 0; j < c; ++j)
      row[j] = soff[b] + Index(result.index(j)), drow[j] = result.distance(j);
    for (size_t j = c; j < kk; ++j) row[j] = pad, drow[j] = inf;
  };
  std::vector<char> failed(size_t(nq), 0);
#pragma omp parallel num_threads(threads) if (threads > 1 && nq > 256)
  {
    std::vector<uint64_t> keys(cap);
    BoundedTopK result(keys.data(), cap, unbounded);
#pragma omp for schedule(dynamic, 256)
    for (Index pos = 0; pos < nq; ++pos) {
      const Index i = order[pos];
      const Index b = cloud_of(qoff, i);
      const CloudIndex& cloud = *forest.clouds[b];
      result.reset();
      const size_t cloud_cap = std::min(cap, cloud.n);
      if (!cloud.knn_search(queries.row(i), result, cloud_cap)) {
        failed[i] = 1;
        continue;
      }
      result.finish();
      write_row(i, b, result);
    }
  }
  // Queries the grid could not answer exactly (outliers, queries far from their cloud): a
  // brute-force scan when a cloud has only a few, else that cloud's kd-tree.
  constexpr Index kMaxBruteForce = 32;
  std::vector<Index> retry;
  for (Index i = 0; i < nq; ++i) {
    if (failed[i]) retry.push_back(i);
  }
  if (retry.empty()) return;
  std::vector<Index> per_cloud(forest.clouds.size(), 0);
  for (Index i : retry) ++per_cloud[cloud_of(qoff, i)];
#pragma omp parallel for num_threads(threads) if (threads > 1) schedule(dynamic, 1)
  for (Index b = 0; b < Index(per_cloud.size()); ++b) {
    if (per_cloud[b] > kMaxBruteForce) forest.clouds[b]->build_tree();
  }
  const Index nr = Index(retry.size());
#pragma omp parallel num_threads(threads) if (threads > 1 && nr > 256)
  {
    std::vector<uint64_t> keys(cap);
    BoundedTopK result(keys.data(), cap, unbounded);
#pragma omp for schedule(dynamic, 64)
    for (Index t = 0; t < nr; ++t) {
      const Index i = retry[t];
      const Index b = cloud_of(qoff, i);
      const CloudIndex& cloud = *forest.clouds[b];
      result.reset();
      if (cloud.tree) {
        cloud.tree_search(queries.row(i), result);
      } else {
        cloud.scan_all(queries.row(i), result);
      }
      result.finish();
      write_row(i, b, result);
    }
  }
}

}  // namespace oaaformer

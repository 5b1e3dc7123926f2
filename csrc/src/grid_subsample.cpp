#include "oaaformer/grid_subsample.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <limits>
#include <mutex>
#include <sstream>
#include <stdexcept>
#include <unordered_map>
#include <utility>

#include "oaaformer/fast_math.h"
#include "oaaformer/parallel.h"
#include "oaaformer/validate.h"

namespace oaaformer {

namespace {

constexpr const char* kFunc = "grid_subsample";
constexpr float kMaxKey = 4611686018427387904.0f;  // 2^62: keeps key arithmetic in int64

// The official GeoTransformer / KPConv grid (grid_subsampling_cpu.cpp), float32 throughout:
// origin o = floor(min * float(1 / v)) * v per axis (min over the cloud), voxel index
// i = floor((p - o) / v). `Grid` holds o and v; every pass calls `index` so that they agree.
struct Grid {
  float origin[3];
  float voxel;
  float index(float x, int d) const { return floor_exact((x - origin[d]) / voxel); }
};

// Per-axis min and max of one cloud (float32, as the official min_point / max_point).
void bounds(const float* p, Index n, int threads, float lo[3], float hi[3]) {
  float lo0 = p[0], lo1 = p[1], lo2 = p[2], hi0 = p[0], hi1 = p[1], hi2 = p[2];
#pragma omp parallel for num_threads(threads) if (threads > 1 && n > 65536) schedule(static) \
    reduction(min : lo0, lo1, lo2) reduction(max : hi0, hi1, hi2)
  for (Index i = 0; i < n; ++i) {
    lo0 = std::min(lo0, p[3 * i]), lo1 = std::min(lo1, p[3 * i + 1]),
    lo2 = std::min(lo2, p[3 * i + 2]);
    hi0 = std::max(hi0, p[3 * i]), hi1 = std::max(hi1, p[3 * i + 1]),
    hi2 = std::max(hi2, p[3 * i + 2]);
  }
  lo[0] = lo0, lo[1] = lo1, lo[2] = lo2, hi[0] = hi0, hi[1] = hi1, hi[2] = hi2;
}

// Rounded in float32, the origin can lie an ulp above the minimum: that point's index is then
// -1, which the official linear key iX + nX * iY + nX * nY * iZ (size_t) wraps into the voxel
// (nX - 1, iY - 1, iZ). Carrying the borrow the same way (mixed radix nX, nY) gives the voxel
// the official key names, as a triple with 0 <= i < nX, 0 <= j < nY.
inline void carry(Index& i, Index& j, Index& k, Index nx, Index ny) {
  if (i < 0) {
    const Index c = (-i + nx - 1) / nx;
    i += c * nx, j -= c;
  }
  if (j < 0) {
    const Index c = (-j + ny - 1) / ny;
    j += c * ny, k -= c;
  }
}

// Stable LSD radix sort of (key, index) by key over `bits` significant bits. Stability keeps
// equal keys in input order, so the barycentre sums run in input order (matches the oracle).
void radix_sort(std::vector<uint64_t>& keys, std::vector<uint32_t>& order, int bits) {
  constexpr int kDigit = 11;
  constexpr size_t kBuckets = size_t(1) << kDigit;
  const size_t n = keys.size();
  std::vector<uint64_t> keys_tmp(n);
  std::vector<uint32_t> order_tmp(n);
  std::vector<size_t> count(kBuckets);
  for (int shift = 0; shift < bits; shift += kDigit) {
    std::fill(count.begin(), count.end(), 0);
    for (size_t i = 0; i < n; ++i) ++count[(keys[i] >> shift) & (kBuckets - 1)];
    size_t sum = 0;
    for (size_t b = 0; b < kBuckets; ++b) {
      const size_t c = count[b];
      count[b] = sum;
      sum += c;
    }
    for (size_t i = 0; i < n; ++i) {
      const size_t dst = count[(keys[i] >> shift) & (kBuckets - 1)]++;
      keys_tmp[dst] = keys[i];
      order_tmp[dst] = order[i];
    }
    keys.swap(keys_tmp);
    order.swap(order_tmp);
  }
}

// The official voxels come out in the iteration order of a default-constructed
// std::unordered_map<size_t, SampledData>. With libstdc++ (GCC's standard library, which the
// official extension is built with on Linux) that order is a function of the keys and their
// insertion order, replayed here without the map's pointer chasing (as fast as the map at 10^4
// voxels, 1.5x at 10^5, 5x at 5 * 10^5; csrc/tests/test_grid_subsample.cpp checks the replay
// against the map itself, which would also catch a standard library that keeps its nodes
// otherwise):
// * the map is one singly linked list grouped by bucket (key % bucket count). An insertion puts
//   the node first in its bucket's group, or opens a new group at the head of the list;
// * a rehash empties the buckets and re-inserts the nodes in list order by the same rule.
// So after each rehash the list is the sequence processed since it began (the old list, then
// the insertions up to the next rehash) grouped by bucket: groups in descending order of their
// first element, each group's elements in descending order.
// When the map rehashes, and to how many buckets, depends on the element count only: measured
// once per process with the map itself (inserting 0, 1, 2, ...), kept and extended on demand.
std::vector<std::pair<size_t, size_t>> rehash_points(size_t m) {
  static std::mutex mu;
  static std::vector<std::pair<size_t, size_t>> table;  // (insertion index, new bucket count)
  static size_t probed = 0;
  std::lock_guard<std::mutex> lock(mu);
  if (probed < m) {
    const size_t target = std::max(m, 2 * probed);
    std::unordered_map<std::size_t, char> probe;
    std::vector<std::pair<size_t, size_t>> t = {{0, probe.bucket_count()}};
    for (size_t i = 0; i < target; ++i) {
      probe.emplace(
          i, 0);  // a rehash happens before the insertion: element i lands in the new buckets
      if (probe.bucket_count() == t.back().second) continue;
      if (t.back().first == i) {
        t.back().second = probe.bucket_count();
      } else {
        t.emplace_back(i, probe.bucket_count());
      }
    }
    table.swap(t);
    probed = target;
  }
  const auto end = std::lower_bound(table.begin(), table.end(), std::make_pair(m, size_t(0)));
  return {table.begin(), end};
}

// Positions into `keys` (distinct) in the iteration order of a default-constructed
// std::unordered_map<size_t, ...> into which they were inserted in order (see above). Empty when
// a bucket count does not fit 32 bits (more than ~2^31 voxels in one cloud).
std::vector<uint32_t> unordered_map_order(const std::vector<uint64_t>& keys) {
  const auto rehashes = rehash_points(keys.size());
  std::vector<uint64_t> list_key, seq_key;
  std::vector<uint32_t> list, seq, bucket;
  struct Group {
    uint32_t first, count;  // first position in the sequence; count, then the output offset
  };
  std::vector<Group> groups;
  constexpr uint32_t kUnset = std::numeric_limits<uint32_t>::max();
  for (size_t e = 0; e < rehashes.size(); ++e) {
    const size_t lo = rehashes[e].first, buckets = rehashes[e].second;
    const size_t hi = e + 1 < rehashes.size() ? rehashes[e + 1].first : keys.size();
    if (buckets > kUnset) return {};
    seq.swap(list), seq_key.swap(list_key);
    for (size_t i = lo; i < hi; ++i) seq.push_back(uint32_t(i)), seq_key.push_back(keys[i]);
    const size_t s = seq.size();
    groups.assign(buckets, Group{kUnset, 0});
    bucket.resize(s);
    for (size_t i = 0; i < s; ++i) {  // (branch-free: these branches are coin flips)
      const uint32_t b = uint32_t(seq_key[i] % buckets);
      bucket[i] = b;
      groups[b].first = std::min(groups[b].first, uint32_t(i));
      ++groups[b].count;
    }
    uint32_t offset = 0;
    for (size_t i = s; i-- > 0;) {  // groups by descending first element
      Group& g = groups[bucket[i]];
      const bool head = g.first == uint32_t(i);
      const uint32_t c = g.count;
      g.count = head ? offset : c;
      offset += head ? c : 0;
    }
    list.resize(s), list_key.resize(s);
    for (size_t i = s; i-- > 0;) {  // each group in descending order
      const uint32_t at = groups[bucket[i]].count++;
      list[at] = seq[i], list_key[at] = seq_key[i];
    }
    seq.clear(), seq_key.clear();
  }
  return list;
}

// Subsamples one cloud p[0..n) into `out` (3 floats per voxel). Returns false when a voxel index
// is not finite or does not fit (the caller throws, outside any parallel region).
bool subsample_cloud(const float* p, Index n, float voxel, int threads, std::vector<float>& out) {
  out.clear();
  if (n == 0) return true;
  // Pass 0: the grid. The official `minCorner * (1. / voxel_size)`: the reciprocal in double,
  // converted to float for the float product; then floor and a float product with v.
  float lo[3], hi[3];
  bounds(p, n, threads, lo, hi);
  Grid grid;
  grid.voxel = voxel;
  const float inv = static_cast<float>(1.0 / static_cast<double>(voxel));
  for (int d = 0; d < 3; ++d) grid.origin[d] = floor_exact(lo[d] * inv) * voxel;
  // its nX, nY: index of the maximum + 1 (the same expression as every point's index)
  const float top0 = grid.index(hi[0], 0), top1 = grid.index(hi[1], 1);
  if (!(std::fabs(top0) < kMaxKey && std::fabs(top1) < kMaxKey)) return false;
  const Index nx = static_cast<Index>(top0) + 1, ny = static_cast<Index>(top1) + 1;

  // Pass 1: integer voxel indices (stored), their range per axis and the overflow check.
  std::vector<Index> k3(3 * size_t(n));
  Index lo0 = std::numeric_limits<Index>::max(), lo1 = lo0, lo2 = lo0;
  Index hi0 = std::numeric_limits<Index>::min(), hi1 = hi0, hi2 = hi0;
  int bad = 0;
#pragma omp parallel for num_threads(threads) if (threads > 1 && n > 65536) schedule(static) \
    reduction(min : lo0, lo1, lo2) reduction(max : hi0, hi1, hi2) reduction(| : bad)
  for (Index i = 0; i < n; ++i) {
    const float k0 = grid.index(p[3 * i], 0), k1 = grid.index(p[3 * i + 1], 1),
                k2 = grid.index(p[3 * i + 2], 2);
    if (!(std::fabs(k0) < kMaxKey && std::fabs(k1) < kMaxKey && std::fabs(k2) < kMaxKey)) {
      bad = 1;
      continue;
    }
    Index i0 = static_cast<Index>(k0), i1 = static_cast<Index>(k1), i2 = static_cast<Index>(k2);
    carry(i0, i1, i2, nx, ny);
    k3[3 * i] = i0, k3[3 * i + 1] = i1, k3[3 * i + 2] = i2;
    lo0 = std::min(lo0, i0), lo1 = std::min(lo1, i1), lo2 = std::min(lo2, i2);
    hi0 = std::max(hi0, i0), hi1 = std::max(hi1, i1), hi2 = std::max(hi2, i2);
  }
  if (bad) return false;

  // Linear key (i-lo0)*e1*e2 + (j-lo1)*e2 + (k-lo2): ascending linear key == ascending (i,j,k).
  const uint64_t e0 = uint64_t(hi0 - lo0) + 1, e1 = uint64_t(hi1 - lo1) + 1,
                 e2 = uint64_t(hi2 - lo2) + 1;
  const unsigned __int128 cells = (unsigned __int128)e0 * e1 * e2;
  std::vector<uint32_t> order(static_cast<size_t>(n));
  for (Index i = 0; i < n; ++i) order[i] = static_cast<uint32_t>(i);
  std::vector<uint64_t> keys(static_cast<size_t>(n));
  if (cells <= (unsigned __int128)std::numeric_limits<uint64_t>::max()) {
#pragma omp parallel for num_threads(threads) if (threads > 1 && n > 65536) schedule(static)
    for (Index i = 0; i < n; ++i) {
      const uint64_t a = uint64_t(k3[3 * i] - lo0), b = uint64_t(k3[3 * i + 1] - lo1),
                     c = uint64_t(k3[3 * i + 2] - lo2);
      keys[i] = (a * e1 + b) * e2 + c;
    }
    const uint64_t max_key = uint64_t(cells - 1);
    const int bits = max_key == 0 ? 0 : 64 - __builtin_clzll(max_key);
    radix_sort(keys, order, bits);
  } else {
    // Coordinates spread over > 2^64 cells: sort by the key triple, ties by input index, then
    // replace keys by their rank so the run detection below works unchanged.
    auto key_of = [&](uint32_t i) {
      return std::array<Index, 3>{k3[3 * size_t(i)], k3[3 * size_t(i) + 1], k3[3 * size_t(i) + 2]};
    };
    std::stable_sort(order.begin(), order.end(),
                     [&](uint32_t a, uint32_t b) { return key_of(a) < key_of(b); });
    uint64_t rank = 0;
    for (Index i = 0; i < n; ++i) {
      if (i > 0 && key_of(order[i]) != key_of(order[i - 1])) ++rank;
      keys[i] = rank;
    }
  }

  // Runs of equal keys are voxels. Barycentres as the official SampledData: a float32 sum in input
  // order, times float(1.0 / count). `voxel_at[i]`: the voxel whose first point is i (the stable
  // sort leaves a run's smallest input index first), else kNone.
  size_t voxels = 1;
  for (Index i = 1; i < n; ++i) voxels += keys[i] != keys[i - 1];
  std::vector<float> sorted(voxels * 3);
  constexpr uint32_t kNone = std::numeric_limits<uint32_t>::max();
  std::vector<uint32_t> voxel_at(static_cast<size_t>(n), kNone);
  size_t v = 0;
  for (Index start = 0; start < n;) {
    Index end = start;
    float sx = 0.f, sy = 0.f, sz = 0.f;
    while (end < n && keys[end] == keys[start]) {
      const float* q = p + 3 * size_t(order[end]);
      sx += q[0], sy += q[1], sz += q[2];
      ++end;
    }
    const float w = static_cast<float>(1.0 / static_cast<double>(end - start));
    sorted[3 * v] = sx * w, sorted[3 * v + 1] = sy * w, sorted[3 * v + 2] = sz * w;
    voxel_at[order[start]] = static_cast<uint32_t>(v);
    ++v;
    start = end;
  }

  // Output order: the official's, the iteration order of its std::unordered_map<size_t, ...>
  // after its point loop, which inserts each voxel's linear key iX + nX * iY + nX * nY * iZ
  // (mod 2^64) at the voxel's first point (see unordered_map_order). The order matters beyond
  // the level itself: the next level sums its voxels' points in this order (float32), so only
  // the official order gives the official barycentres there. Where two voxels could share an
  // official key (a cloud spanning more than 2^64 voxels: the official would merge them), the
  // order stays ascending (i, j, k).
  // Official keys are distinct when their exact values span at most 2^64: i + nX j lies in
  // [0, nX nY), so the span is nX nY (k_max - k_min + 1).
  constexpr unsigned __int128 kTwo64 = (unsigned __int128)1 << 64;
  const unsigned __int128 plane = (unsigned __int128)uint64_t(nx) * uint64_t(ny);
  if (!(plane <= kTwo64 && plane * (uint64_t(hi2 - lo2) + 1) <= kTwo64)) {
    out = std::move(sorted);  // ascending (i, j, k)
    return true;
  }
  // voxels by first point: the official's insertion order, and their official keys
  std::vector<uint32_t> inserted;
  std::vector<uint64_t> official;
  inserted.reserve(voxels), official.reserve(voxels);
  const uint64_t ux = uint64_t(nx), uxy = uint64_t(nx) * uint64_t(ny);  // wrapping, as its size_t
  for (Index i = 0; i < n; ++i) {
    if (voxel_at[i] == kNone) continue;
    const Index* k = &k3[3 * size_t(i)];
    inserted.push_back(voxel_at[i]);
    official.push_back(uint64_t(k[0]) + ux * uint64_t(k[1]) + uxy * uint64_t(k[2]));
  }
  const std::vector<uint32_t> at = unordered_map_order(official);
  if (at.empty()) {  // ascending (i, j, k)
    out = std::move(sorted);
    return true;
  }
  out.resize(voxels * 3);
  for (size_t w = 0; w < voxels; ++w)
    std::copy_n(&sorted[3 * size_t(inserted[at[w]])], 3, &out[3 * w]);
  return true;
}

}  // namespace

GridSubsampleResult grid_subsample(PointsView points, LengthsView lengths, double voxel_size,
                                   int num_threads) {
  check_positive_finite(kFunc, "voxel_size", voxel_size);
  // the official extension takes the voxel size as a float (its pybind signature)
  const float voxel = static_cast<float>(voxel_size);
  if (!(voxel > 0.f) || !std::isfinite(voxel)) {
    std::ostringstream os;
    os << kFunc
       << ": voxel_size must be within the float32 range (the voxel arithmetic is float32), "
       << "got " << voxel_size;
    throw std::invalid_argument(os.str());
  }
  check_points(kFunc, "points", points);
  const std::vector<Index> offsets =
      check_lengths(kFunc, "lengths", lengths, points.rows, "points");
  const int threads = resolve_threads(num_threads);
  const Index B = lengths.size;
  for (Index b = 0; b < B; ++b) {
    if (lengths[b] > Index(std::numeric_limits<uint32_t>::max())) {
      throw std::invalid_argument(std::string(kFunc) + ": lengths entries must be < 2^32, got " +
                                  std::to_string(lengths[b]) + " at index " + std::to_string(b));
    }
  }

  std::vector<std::vector<float>> per_cloud(static_cast<size_t>(B));
  std::vector<char> ok(static_cast<size_t>(B), 1);
  if (B > 1 && threads > 1) {
    // Clouds are independent: parallel over clouds, each serial inside.
#pragma omp parallel for num_threads(threads) if (threads > 1) schedule(dynamic, 1)
    for (Index b = 0; b < B; ++b) {
      ok[b] = subsample_cloud(points.row(offsets[b]), lengths[b], voxel, 1, per_cloud[b]);
    }
  } else {
    for (Index b = 0; b < B; ++b) {
      ok[b] = subsample_cloud(points.row(offsets[b]), lengths[b], voxel, threads, per_cloud[b]);
    }
  }
  for (Index b = 0; b < B; ++b) {
    if (!ok[b]) {
      std::ostringstream os;
      os << kFunc << ": voxel_size too small for the coordinates (the voxel indices "
         << "(points - origin) / voxel_size must be finite and < 2^62 in float32), got voxel_size="
         << voxel_size << " for cloud " << b;
      throw std::invalid_argument(os.str());
    }
  }

  GridSubsampleResult result;
  result.lengths.resize(static_cast<size_t>(B));
  if (B == 1) {  // the common single-cloud call: no concatenation copy
    result.lengths[0] = Index(per_cloud[0].size() / 3);
    result.points = std::move(per_cloud[0]);
    return result;
  }
  size_t total = 0;
  for (Index b = 0; b < B; ++b) total += per_cloud[b].size();
  result.points.reserve(total);
  for (Index b = 0; b < B; ++b) {
    result.lengths[b] = Index(per_cloud[b].size() / 3);
    result.points.insert(result.points.end(), per_cloud[b].begin(), per_cloud[b].end());
  }
  return result;
}

}  // namespace oaaformer

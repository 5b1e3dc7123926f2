#include "oaaformer/grid_subsample.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <limits>
#include <sstream>
#include <stdexcept>

#include "oaaformer/fast_math.h"
#include "oaaformer/parallel.h"
#include "oaaformer/validate.h"

namespace oaaformer {

namespace {

constexpr const char* kFunc = "grid_subsample";
constexpr double kMaxKey = 4611686018427387904.0;  // 2^62: keeps key arithmetic in int64

// Voxel key of one coordinate; the same expression everywhere so every pass agrees.
inline double voxel_key(float x, double voxel) { return floor_exact(static_cast<double>(x) / voxel); }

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

// Subsamples one cloud p[0..n) into `out` (3 floats per voxel). Returns false when a voxel key
// does not fit (the caller throws, outside any parallel region).
bool subsample_cloud(const float* p, Index n, double voxel, int threads, std::vector<float>& out) {
  out.clear();
  if (n == 0) return true;
  // Pass 1: integer keys (one division per coordinate, stored), their range per axis and the
  // overflow check.
  std::vector<Index> k3(3 * size_t(n));
  Index lo0 = std::numeric_limits<Index>::max(), lo1 = lo0, lo2 = lo0;
  Index hi0 = std::numeric_limits<Index>::min(), hi1 = hi0, hi2 = hi0;
  int bad = 0;
#pragma omp parallel for num_threads(threads) if (threads > 1 && n > 65536) schedule(static) \
    reduction(min : lo0, lo1, lo2) reduction(max : hi0, hi1, hi2) reduction(| : bad)
  for (Index i = 0; i < n; ++i) {
    const double k0 = voxel_key(p[3 * i], voxel), k1 = voxel_key(p[3 * i + 1], voxel),
                 k2 = voxel_key(p[3 * i + 2], voxel);
    if (!(std::fabs(k0) < kMaxKey && std::fabs(k1) < kMaxKey && std::fabs(k2) < kMaxKey)) {
      bad = 1;
      continue;
    }
    const Index i0 = static_cast<Index>(k0), i1 = static_cast<Index>(k1),
                i2 = static_cast<Index>(k2);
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

  // Runs of equal keys are voxels; barycentres in double, summed in input order.
  size_t voxels = 1;
  for (Index i = 1; i < n; ++i) voxels += keys[i] != keys[i - 1];
  out.resize(voxels * 3);
  size_t v = 0;
  for (Index start = 0; start < n;) {
    Index end = start;
    double sx = 0.0, sy = 0.0, sz = 0.0;
    while (end < n && keys[end] == keys[start]) {
      const float* q = p + 3 * size_t(order[end]);
      sx += q[0], sy += q[1], sz += q[2];
      ++end;
    }
    const double cnt = double(end - start);
    out[3 * v] = float(sx / cnt), out[3 * v + 1] = float(sy / cnt), out[3 * v + 2] = float(sz / cnt);
    ++v;
    start = end;
  }
  return true;
}

}  // namespace

GridSubsampleResult grid_subsample(PointsView points, LengthsView lengths, double voxel_size,
                                   int num_threads) {
  check_positive_finite(kFunc, "voxel_size", voxel_size);
  check_points(kFunc, "points", points);
  const std::vector<Index> offsets = check_lengths(kFunc, "lengths", lengths, points.rows, "points");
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
      ok[b] = subsample_cloud(points.row(offsets[b]), lengths[b], voxel_size, 1, per_cloud[b]);
    }
  } else {
    for (Index b = 0; b < B; ++b) {
      ok[b] = subsample_cloud(points.row(offsets[b]), lengths[b], voxel_size, threads, per_cloud[b]);
    }
  }
  for (Index b = 0; b < B; ++b) {
    if (!ok[b]) {
      std::ostringstream os;
      os << kFunc << ": voxel_size too small for the coordinates (|points / voxel_size| must be "
         << "< 2^62), got voxel_size=" << voxel_size << " for cloud " << b;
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

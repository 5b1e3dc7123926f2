#include "fsr_kernels.h"

#include <string>

// Every path must round exactly like the scalar definition: no fused multiply-add. GCC treats
// _mm*_mul_ps/_mm*_add_ps as plain vector arithmetic and would contract them (its default is
// -ffp-contract=fast even with -std=c++17).
#if defined(__clang__)
#pragma STDC FP_CONTRACT OFF
#elif defined(__GNUC__)
#pragma GCC optimize("fp-contract=off")
#endif

#if (defined(__x86_64__) || defined(_M_X64)) && (defined(__GNUC__) || defined(__clang__))
#define OAA_FSR_X86 1
#if defined(__GNUC__) && !defined(__clang__)
// GCC 12 flags _mm512_undefined_ps() inside its own intrinsics (a known false positive).
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif
#include <immintrin.h>
#endif

namespace oaaformer::fsr_detail {

namespace {

void compat_row_scalar(const float* pi, const float* qi, const SoaView& c, Index n, float inv_dc2,
                       float* out) {
  for (Index j = 0; j < n; ++j) {
    out[j] = compat_scalar(pi, qi, c.px[j], c.py[j], c.pz[j], c.qx[j], c.qy[j], c.qz[j], inv_dc2);
  }
}

Index count_inliers_scalar(const float* Rt, const SoaView& c, Index n, float tau2, uint8_t* flags) {
  Index count = 0;
  for (Index j = 0; j < n; ++j) {
    const bool in = inlier_scalar(Rt, c.px[j], c.py[j], c.pz[j], c.qx[j], c.qy[j], c.qz[j], tau2);
    count += in;
    if (flags) flags[j] = in;
  }
  return count;
}

Index compat_row_positive_scalar(const float* pi, const float* qi, const SoaView& c, Index n,
                                 float inv_dc2, float* out, int32_t* idx) {
  compat_row_scalar(pi, qi, c, n, inv_dc2, out);
  Index count = 0;
  for (Index j = 0; j < n; ++j) {  // branchless compaction
    idx[count] = static_cast<int32_t>(j);
    count += out[j] > 0.0f;
  }
  return count;
}

double lanes_sum(const double* acc) {
  double total = 0.0;
  for (int l = 0; l < 16; ++l) total += acc[l];
  return total;
}

// Adds terms [from, n) to the 16 lane accumulators (the tail of every path, and the scalar path).
void dot16_tail(const float* a, const double* x, Index from, Index n, double* acc) {
  for (Index j = from; j < n; ++j) acc[j & 15] += static_cast<double>(a[j]) * x[j];
}

double dot16_scalar(const float* a, const double* x, Index n) {
  double acc[16] = {0.0};
  dot16_tail(a, x, 0, n, acc);
  return lanes_sum(acc);
}

// Writes the lane bits of `bits` (lowest = element j) as 0/1 bytes to flags[j .. j + lanes).
inline void store_flags(unsigned bits, Index lanes, uint8_t* flags) {
  for (Index l = 0; l < lanes; ++l) flags[l] = (bits >> l) & 1u;
}

#ifdef OAA_FSR_X86
// AVX-512: 16 lanes, the tail through masked loads/stores so every element takes this path.
__attribute__((target("avx512f"))) void compat_row_avx512(const float* pi, const float* qi,
                                                          const SoaView& c, Index n, float inv_dc2,
                                                          float* out) {
  const __m512 pix = _mm512_set1_ps(pi[0]), piy = _mm512_set1_ps(pi[1]),
               piz = _mm512_set1_ps(pi[2]);
  const __m512 qix = _mm512_set1_ps(qi[0]), qiy = _mm512_set1_ps(qi[1]),
               qiz = _mm512_set1_ps(qi[2]);
  const __m512 inv = _mm512_set1_ps(inv_dc2), one = _mm512_set1_ps(1.0f),
               zero = _mm512_setzero_ps();
  for (Index j = 0; j < n; j += 16) {
    const Index left = n - j;
    const __mmask16 k = left >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << left) - 1u);
    const __m512 dx = _mm512_sub_ps(pix, _mm512_maskz_loadu_ps(k, c.px + j));
    const __m512 dy = _mm512_sub_ps(piy, _mm512_maskz_loadu_ps(k, c.py + j));
    const __m512 dz = _mm512_sub_ps(piz, _mm512_maskz_loadu_ps(k, c.pz + j));
    const __m512 ex = _mm512_sub_ps(qix, _mm512_maskz_loadu_ps(k, c.qx + j));
    const __m512 ey = _mm512_sub_ps(qiy, _mm512_maskz_loadu_ps(k, c.qy + j));
    const __m512 ez = _mm512_sub_ps(qiz, _mm512_maskz_loadu_ps(k, c.qz + j));
    const __m512 a = _mm512_sqrt_ps(_mm512_add_ps(
        _mm512_add_ps(_mm512_mul_ps(dx, dx), _mm512_mul_ps(dy, dy)), _mm512_mul_ps(dz, dz)));
    const __m512 b = _mm512_sqrt_ps(_mm512_add_ps(
        _mm512_add_ps(_mm512_mul_ps(ex, ex), _mm512_mul_ps(ey, ey)), _mm512_mul_ps(ez, ez)));
    const __m512 d = _mm512_sub_ps(a, b);
    const __m512 m = _mm512_sub_ps(one, _mm512_mul_ps(_mm512_mul_ps(d, d), inv));
    _mm512_mask_storeu_ps(out + j, k, _mm512_max_ps(m, zero));
  }
}

__attribute__((target("avx512f"))) Index count_inliers_avx512(const float* Rt, const SoaView& c,
                                                              Index n, float tau2, uint8_t* flags) {
  __m512 r[9];
  for (int i = 0; i < 9; ++i) r[i] = _mm512_set1_ps(Rt[i]);
  const __m512 t0 = _mm512_set1_ps(Rt[9]), t1 = _mm512_set1_ps(Rt[10]), t2 = _mm512_set1_ps(Rt[11]),
               tau = _mm512_set1_ps(tau2);
  Index count = 0;
  for (Index j = 0; j < n; j += 16) {
    const Index left = n - j;
    const __mmask16 k = left >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << left) - 1u);
    const __m512 px = _mm512_maskz_loadu_ps(k, c.px + j), py = _mm512_maskz_loadu_ps(k, c.py + j),
                 pz = _mm512_maskz_loadu_ps(k, c.pz + j);
    const __m512 x = _mm512_sub_ps(
        _mm512_add_ps(_mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(r[0], px), _mm512_mul_ps(r[1], py)),
                                    _mm512_mul_ps(r[2], pz)),
                      t0),
        _mm512_maskz_loadu_ps(k, c.qx + j));
    const __m512 y = _mm512_sub_ps(
        _mm512_add_ps(_mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(r[3], px), _mm512_mul_ps(r[4], py)),
                                    _mm512_mul_ps(r[5], pz)),
                      t1),
        _mm512_maskz_loadu_ps(k, c.qy + j));
    const __m512 z = _mm512_sub_ps(
        _mm512_add_ps(_mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(r[6], px), _mm512_mul_ps(r[7], py)),
                                    _mm512_mul_ps(r[8], pz)),
                      t2),
        _mm512_maskz_loadu_ps(k, c.qz + j));
    const __m512 s =
        _mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(x, x), _mm512_mul_ps(y, y)), _mm512_mul_ps(z, z));
    const __mmask16 in = _mm512_mask_cmp_ps_mask(k, s, tau, _CMP_LT_OQ);
    count += __builtin_popcount(static_cast<unsigned>(in));
    if (flags) store_flags(static_cast<unsigned>(in), left >= 16 ? 16 : left, flags + j);
  }
  return count;
}

__attribute__((target("avx512f"))) Index compat_row_positive_avx512(const float* pi,
                                                                    const float* qi,
                                                                    const SoaView& c, Index n,
                                                                    float inv_dc2, float* out,
                                                                    int32_t* idx) {
  compat_row_avx512(pi, qi, c, n, inv_dc2, out);
  const __m512 zero = _mm512_setzero_ps();
  const __m512i lane = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
  Index count = 0;
  for (Index j = 0; j < n; j += 16) {
    const Index left = n - j;
    const __mmask16 k = left >= 16 ? (__mmask16)0xFFFF : (__mmask16)((1u << left) - 1u);
    const __mmask16 pos =
        _mm512_mask_cmp_ps_mask(k, _mm512_maskz_loadu_ps(k, out + j), zero, _CMP_GT_OQ);
    const __m512i ids = _mm512_add_epi32(_mm512_set1_epi32(static_cast<int>(j)), lane);
    _mm512_mask_compressstoreu_epi32(idx + count, pos, ids);
    count += __builtin_popcount(static_cast<unsigned>(pos));
  }
  return count;
}

__attribute__((target("avx512f"))) double dot16_avx512(const float* a, const double* x, Index n) {
  __m512d lo = _mm512_setzero_pd(), hi = _mm512_setzero_pd();
  Index j = 0;
  for (; j + 16 <= n; j += 16) {
    const __m512 a16 = _mm512_loadu_ps(a + j);
    const __m512d alo = _mm512_cvtps_pd(_mm512_castps512_ps256(a16));
    const __m512d ahi =
        _mm512_cvtps_pd(_mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(a16), 1)));
    lo = _mm512_add_pd(lo, _mm512_mul_pd(alo, _mm512_loadu_pd(x + j)));
    hi = _mm512_add_pd(hi, _mm512_mul_pd(ahi, _mm512_loadu_pd(x + j + 8)));
  }
  alignas(64) double acc[16];
  _mm512_store_pd(acc, lo);
  _mm512_store_pd(acc + 8, hi);
  dot16_tail(a, x, j, n, acc);
  return lanes_sum(acc);
}

// AVX2: 8 lanes, the tail through maskload/maskstore.
__attribute__((target("avx2"))) inline __m256i tail_mask8(Index left) {
  const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  const int l = left >= 8 ? 8 : static_cast<int>(left);
  return _mm256_cmpgt_epi32(_mm256_set1_epi32(l), lane);
}

__attribute__((target("avx2"))) void compat_row_avx2(const float* pi, const float* qi,
                                                     const SoaView& c, Index n, float inv_dc2,
                                                     float* out) {
  const __m256 pix = _mm256_set1_ps(pi[0]), piy = _mm256_set1_ps(pi[1]),
               piz = _mm256_set1_ps(pi[2]);
  const __m256 qix = _mm256_set1_ps(qi[0]), qiy = _mm256_set1_ps(qi[1]),
               qiz = _mm256_set1_ps(qi[2]);
  const __m256 inv = _mm256_set1_ps(inv_dc2), one = _mm256_set1_ps(1.0f),
               zero = _mm256_setzero_ps();
  for (Index j = 0; j < n; j += 8) {
    const __m256i k = tail_mask8(n - j);
    const __m256 dx = _mm256_sub_ps(pix, _mm256_maskload_ps(c.px + j, k));
    const __m256 dy = _mm256_sub_ps(piy, _mm256_maskload_ps(c.py + j, k));
    const __m256 dz = _mm256_sub_ps(piz, _mm256_maskload_ps(c.pz + j, k));
    const __m256 ex = _mm256_sub_ps(qix, _mm256_maskload_ps(c.qx + j, k));
    const __m256 ey = _mm256_sub_ps(qiy, _mm256_maskload_ps(c.qy + j, k));
    const __m256 ez = _mm256_sub_ps(qiz, _mm256_maskload_ps(c.qz + j, k));
    const __m256 a = _mm256_sqrt_ps(_mm256_add_ps(
        _mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy)), _mm256_mul_ps(dz, dz)));
    const __m256 b = _mm256_sqrt_ps(_mm256_add_ps(
        _mm256_add_ps(_mm256_mul_ps(ex, ex), _mm256_mul_ps(ey, ey)), _mm256_mul_ps(ez, ez)));
    const __m256 d = _mm256_sub_ps(a, b);
    const __m256 m = _mm256_sub_ps(one, _mm256_mul_ps(_mm256_mul_ps(d, d), inv));
    _mm256_maskstore_ps(out + j, k, _mm256_max_ps(m, zero));
  }
}

__attribute__((target("avx2"))) Index count_inliers_avx2(const float* Rt, const SoaView& c, Index n,
                                                         float tau2, uint8_t* flags) {
  __m256 r[9];
  for (int i = 0; i < 9; ++i) r[i] = _mm256_set1_ps(Rt[i]);
  const __m256 t0 = _mm256_set1_ps(Rt[9]), t1 = _mm256_set1_ps(Rt[10]), t2 = _mm256_set1_ps(Rt[11]),
               tau = _mm256_set1_ps(tau2);
  Index count = 0;
  for (Index j = 0; j < n; j += 8) {
    const Index left = n - j;
    const __m256i k = tail_mask8(left);
    const __m256 px = _mm256_maskload_ps(c.px + j, k), py = _mm256_maskload_ps(c.py + j, k),
                 pz = _mm256_maskload_ps(c.pz + j, k);
    const __m256 x = _mm256_sub_ps(
        _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(r[0], px), _mm256_mul_ps(r[1], py)),
                                    _mm256_mul_ps(r[2], pz)),
                      t0),
        _mm256_maskload_ps(c.qx + j, k));
    const __m256 y = _mm256_sub_ps(
        _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(r[3], px), _mm256_mul_ps(r[4], py)),
                                    _mm256_mul_ps(r[5], pz)),
                      t1),
        _mm256_maskload_ps(c.qy + j, k));
    const __m256 z = _mm256_sub_ps(
        _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(r[6], px), _mm256_mul_ps(r[7], py)),
                                    _mm256_mul_ps(r[8], pz)),
                      t2),
        _mm256_maskload_ps(c.qz + j, k));
    const __m256 s =
        _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(x, x), _mm256_mul_ps(y, y)), _mm256_mul_ps(z, z));
    const __m256 in = _mm256_and_ps(_mm256_cmp_ps(s, tau, _CMP_LT_OQ), _mm256_castsi256_ps(k));
    const unsigned bits = static_cast<unsigned>(_mm256_movemask_ps(in));
    count += __builtin_popcount(bits);
    if (flags) store_flags(bits, left >= 8 ? 8 : left, flags + j);
  }
  return count;
}

__attribute__((target("avx2"))) Index compat_row_positive_avx2(const float* pi, const float* qi,
                                                               const SoaView& c, Index n,
                                                               float inv_dc2, float* out,
                                                               int32_t* idx) {
  compat_row_avx2(pi, qi, c, n, inv_dc2, out);
  const __m256 zero = _mm256_setzero_ps();
  Index count = 0, j = 0;
  for (; j + 8 <= n; j += 8) {
    unsigned bits = static_cast<unsigned>(
        _mm256_movemask_ps(_mm256_cmp_ps(_mm256_loadu_ps(out + j), zero, _CMP_GT_OQ)));
    while (bits) {
      idx[count++] = static_cast<int32_t>(j + __builtin_ctz(bits));
      bits &= bits - 1;
    }
  }
  for (; j < n; ++j) {
    idx[count] = static_cast<int32_t>(j);
    count += out[j] > 0.0f;
  }
  return count;
}

__attribute__((target("avx2"))) double dot16_avx2(const float* a, const double* x, Index n) {
  __m256d acc4[4] = {_mm256_setzero_pd(), _mm256_setzero_pd(), _mm256_setzero_pd(),
                     _mm256_setzero_pd()};
  Index j = 0;
  for (; j + 16 <= n; j += 16) {
    for (int q = 0; q < 4; ++q) {
      const __m256d aq = _mm256_cvtps_pd(_mm_loadu_ps(a + j + 4 * q));
      acc4[q] = _mm256_add_pd(acc4[q], _mm256_mul_pd(aq, _mm256_loadu_pd(x + j + 4 * q)));
    }
  }
  alignas(32) double acc[16];
  for (int q = 0; q < 4; ++q) _mm256_store_pd(acc + 4 * q, acc4[q]);
  dot16_tail(a, x, j, n, acc);
  return lanes_sum(acc);
}

enum class Path { Scalar, Avx2, Avx512 };

Path detect() {
  __builtin_cpu_init();
  if (__builtin_cpu_supports("avx512f")) return Path::Avx512;
  if (__builtin_cpu_supports("avx2")) return Path::Avx2;
  return Path::Scalar;
}

Path& current_path() {
  static Path p = detect();
  return p;
}

Path path() { return current_path(); }
#endif  // OAA_FSR_X86

}  // namespace

void compat_row(const float* pi, const float* qi, const SoaView& c, Index n, float inv_dc2,
                float* out) {
#ifdef OAA_FSR_X86
  switch (path()) {
    case Path::Avx512:
      return compat_row_avx512(pi, qi, c, n, inv_dc2, out);
    case Path::Avx2:
      return compat_row_avx2(pi, qi, c, n, inv_dc2, out);
    default:
      break;
  }
#endif
  compat_row_scalar(pi, qi, c, n, inv_dc2, out);
}

Index count_inliers(const float* Rt, const SoaView& c, Index n, float tau2, uint8_t* flags) {
#ifdef OAA_FSR_X86
  switch (path()) {
    case Path::Avx512:
      return count_inliers_avx512(Rt, c, n, tau2, flags);
    case Path::Avx2:
      return count_inliers_avx2(Rt, c, n, tau2, flags);
    default:
      break;
  }
#endif
  return count_inliers_scalar(Rt, c, n, tau2, flags);
}

Index compat_row_positive(const float* pi, const float* qi, const SoaView& c, Index n,
                          float inv_dc2, float* out, int32_t* idx) {
#ifdef OAA_FSR_X86
  switch (path()) {
    case Path::Avx512:
      return compat_row_positive_avx512(pi, qi, c, n, inv_dc2, out, idx);
    case Path::Avx2:
      return compat_row_positive_avx2(pi, qi, c, n, inv_dc2, out, idx);
    default:
      break;
  }
#endif
  return compat_row_positive_scalar(pi, qi, c, n, inv_dc2, out, idx);
}

double dot16(const float* a, const double* x, Index n) {
#ifdef OAA_FSR_X86
  switch (path()) {
    case Path::Avx512:
      return dot16_avx512(a, x, n);
    case Path::Avx2:
      return dot16_avx2(a, x, n);
    default:
      break;
  }
#endif
  return dot16_scalar(a, x, n);
}

bool force_simd_path(const char* name) {
  const std::string n(name);
#ifdef OAA_FSR_X86
  const Path best = detect();
  if (n == "avx512" && best == Path::Avx512) return current_path() = Path::Avx512, true;
  if (n == "avx2" && best != Path::Scalar) return current_path() = Path::Avx2, true;
  if (n == "scalar") return current_path() = Path::Scalar, true;
  return false;
#else
  return n == "scalar";
#endif
}

const char* simd_path() {
#ifdef OAA_FSR_X86
  switch (path()) {
    case Path::Avx512:
      return "avx512";
    case Path::Avx2:
      return "avx2";
    default:
      break;
  }
#endif
  return "scalar";
}

}  // namespace oaaformer::fsr_detail

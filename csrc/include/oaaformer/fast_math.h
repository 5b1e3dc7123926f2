// Small exact numeric helpers for the kernels' hot loops.
#pragma once
#include <cmath>
#include <cstdint>

namespace oaaformer {

// std::floor(x) bit for bit, without the libm call that baseline x86-64 (no SSE4.1 roundsd)
// makes: |x| >= 2^52 (and inf) is already integral; below, truncation toward zero is exact.
// NaN is never passed (inputs are validated finite).
inline double floor_exact(double x) {
  if (!(std::fabs(x) < 4503599627370496.0)) return x;  // 2^52
  const double t = static_cast<double>(static_cast<int64_t>(x));
  return t > x ? t - 1.0 : t;
}

// The float32 std::floor(x) the same way (|x| >= 2^23 is integral); NaN and inf come back as
// they are, so a caller's finiteness check still sees them.
inline float floor_exact(float x) {
  if (!(std::fabs(x) < 8388608.0f)) return x;  // 2^23
  const float t = static_cast<float>(static_cast<int32_t>(x));
  return t > x ? t - 1.0f : t;
}

}  // namespace oaaformer

// Minimal assertion helpers for the ctest executables (no external test framework needed).
#pragma once
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <functional>
#include <stdexcept>
#include <string>

namespace oaaformer_test {

inline int& failures() {
  static int n = 0;
  return n;
}

#define OAA_CHECK(cond)                                                             \
  do {                                                                              \
    if (!(cond)) {                                                                  \
      std::fprintf(stderr, "%s:%d: CHECK failed: %s\n", __FILE__, __LINE__, #cond); \
      ++oaaformer_test::failures();                                                 \
    }                                                                               \
  } while (0)

#define OAA_CHECK_NEAR(a, b, tol)                                                            \
  do {                                                                                       \
    const double _a = (a), _b = (b);                                                         \
    if (!(std::fabs(_a - _b) <= (tol))) {                                                    \
      std::fprintf(stderr, "%s:%d: CHECK_NEAR failed: %s=%.10g %s=%.10g tol=%g\n", __FILE__, \
                   __LINE__, #a, _a, #b, _b, (double)(tol));                                 \
      ++oaaformer_test::failures();                                                          \
    }                                                                                        \
  } while (0)

// Expect fn() to throw std::invalid_argument whose message contains `needle`.
inline void check_throws(const std::function<void()>& fn, const std::string& needle,
                         const char* file, int line) {
  try {
    fn();
  } catch (const std::invalid_argument& e) {
    if (std::string(e.what()).find(needle) == std::string::npos) {
      std::fprintf(stderr, "%s:%d: wrong message: '%s' lacks '%s'\n", file, line, e.what(),
                   needle.c_str());
      ++failures();
    }
    return;
  } catch (...) {
    std::fprintf(stderr, "%s:%d: threw something other than std::invalid_argument\n", file, line);
    ++failures();
    return;
  }
  std::fprintf(stderr, "%s:%d: expected std::invalid_argument, nothing thrown\n", file, line);
  ++failures();
}
#define OAA_CHECK_THROWS(expr, needle) \
  oaaformer_test::check_throws([&] { (void)(expr); }, needle, __FILE__, __LINE__)

inline int finish(const char* name) {
  if (failures() == 0) {
    std::printf("%s: all checks passed\n", name);
    return 0;
  }
  std::printf("%s: %d check(s) failed\n", name, failures());
  return 1;
}

}  // namespace oaaformer_test

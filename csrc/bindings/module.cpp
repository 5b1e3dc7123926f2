// The private extension module oaaformer._ext. Each op's glue lives in bind_<op>.cpp and
// registers itself through the functions declared in bindings.h.
#include <pybind11/pybind11.h>

#include <string>

#include "bindings.h"
#include "oaaformer/parallel.h"

namespace py = pybind11;

PYBIND11_MODULE(_ext, m) {
  m.doc() = "oaaformer private C++ core (use oaaformer.ops / oaaformer.registration)";
  m.attr("__version__") = OAAFORMER_VERSION;
  m.def("hardware_threads", &oaaformer::hardware_threads);
  m.def("have_openmp", &oaaformer::have_openmp);
  m.def("serial_after_fork", &oaaformer::serial_after_fork,
        "True in a process forked after a parallel region ran (the ops run serially there)");
#ifdef NDEBUG
  m.attr("build_type") = "Release";
#else
  m.attr("build_type") = "Debug";
#endif
  // compile-time facts for `oaaformer info` and bug reports
#if defined(__clang__) || defined(__GNUC__)
  m.attr("compiler") = __VERSION__;
#elif defined(_MSC_VER)
  m.attr("compiler") = "MSVC " + std::to_string(_MSC_VER);
#else
  m.attr("compiler") = "unknown";
#endif
  m.attr("cplusplus") = static_cast<long>(__cplusplus);
  py::list simd;
#ifdef __SSE4_2__
  simd.append("SSE4.2");
#endif
#ifdef __AVX__
  simd.append("AVX");
#endif
#ifdef __AVX2__
  simd.append("AVX2");
#endif
#ifdef __FMA__
  simd.append("FMA");
#endif
#ifdef __AVX512F__
  simd.append("AVX512F");
#endif
#ifdef __ARM_NEON
  simd.append("NEON");
#endif
  m.attr("simd") = simd;
  oaaformer::bindings::register_all(m);
}

// Conversions from numpy arrays to core views, with shape checks. The Python wrappers
// (oaaformer/ops/_convert.py) already hand over contiguous float32 / int64 arrays; these checks
// keep direct calls of the private module from crashing (std::invalid_argument -> ValueError).
#pragma once
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <stdexcept>
#include <string>

#include "oaaformer/types.h"

namespace oaaformer::bindings {

namespace py = pybind11;
using FloatArray = py::array_t<float, py::array::c_style | py::array::forcecast>;
using IndexArray = py::array_t<int64_t, py::array::c_style | py::array::forcecast>;

inline PointsView points_view(const FloatArray& a, const char* func, const char* arg) {
  if (a.ndim() != 2 || a.shape(1) != 3) {
    std::string got = "ndim " + std::to_string(a.ndim());
    if (a.ndim() == 2)
      got = "shape (" + std::to_string(a.shape(0)) + ", " + std::to_string(a.shape(1)) + ")";
    throw std::invalid_argument(std::string(func) + ": " + arg + " must be (N, 3), got " + got);
  }
  return PointsView{a.data(), static_cast<Index>(a.shape(0))};
}

inline LengthsView lengths_view(const IndexArray& a, const char* func, const char* arg) {
  if (a.ndim() != 1) {
    throw std::invalid_argument(std::string(func) + ": " + arg + " must be (B,), got ndim " +
                                std::to_string(a.ndim()));
  }
  return LengthsView{a.data(), static_cast<Index>(a.shape(0))};
}

// Moves a std::vector into a numpy array without copying (the capsule owns the vector).
template <class T>
py::array_t<T> to_numpy(std::vector<T>&& v, std::vector<py::ssize_t> shape) {
  auto* owner = new std::vector<T>(std::move(v));
  py::capsule free_owner(owner, [](void* p) { delete static_cast<std::vector<T>*>(p); });
  return py::array_t<T>(shape, owner->data(), free_owner);
}

}  // namespace oaaformer::bindings

#pragma once
#include <pybind11/pybind11.h>

namespace oaaformer::bindings {
// Calls every bind_<op>.cpp registration function; see register_all.cpp.
void register_all(pybind11::module_& m);

void bind_ops(pybind11::module_& m);  // bind_ops.cpp: grid_subsample, radius_neighbors, knn
void bind_registration(pybind11::module_& m);  // bind_registration.cpp: weighted_svd, fsr_register
void bind_kpconv(pybind11::module_& m);        // bind_kpconv.cpp: kpconv_aggregate (CPU inference)
}  // namespace oaaformer::bindings

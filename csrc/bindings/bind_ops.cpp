// pybind11 glue for the neighbourhood ops (grid_subsample, radius_neighbors, knn). The GIL is
// released while the kernels run; errors surface as ValueError.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include "bindings.h"
#include "checks.h"
#include "oaaformer/grid_subsample.h"
#include "oaaformer/neighbors.h"

namespace oaaformer::bindings {

namespace {

py::tuple grid_subsample_py(const FloatArray& points, const IndexArray& lengths, double voxel_size,
                            int num_threads) {
  const PointsView p = points_view(points, "grid_subsample", "points");
  const LengthsView l = lengths_view(lengths, "grid_subsample", "lengths");
  GridSubsampleResult r;
  {
    py::gil_scoped_release release;
    r = grid_subsample(p, l, voxel_size, num_threads);
  }
  const auto m = static_cast<py::ssize_t>(r.points.size() / 3);
  const auto b = static_cast<py::ssize_t>(r.lengths.size());
  return py::make_tuple(to_numpy(std::move(r.points), {m, 3}), to_numpy(std::move(r.lengths), {b}));
}

py::array_t<int64_t> radius_neighbors_py(const FloatArray& queries, const FloatArray& supports,
                                         const IndexArray& query_lengths,
                                         const IndexArray& support_lengths, double radius,
                                         int64_t max_neighbors, int num_threads, int method) {
  constexpr const char* f = "radius_neighbors";
  const PointsView q = points_view(queries, f, "queries");
  const PointsView s = points_view(supports, f, "supports");
  const LengthsView ql = lengths_view(query_lengths, f, "query_lengths");
  const LengthsView sl = lengths_view(support_lengths, f, "support_lengths");
  if (method < 0 || method > 2) {
    throw std::invalid_argument(
        "radius_neighbors: method must be 0 (auto), 1 (tree) or 2 (grid), got " +
        std::to_string(method));
  }
  NeighborsResult r;
  {
    py::gil_scoped_release release;
    r = radius_neighbors(q, s, ql, sl, radius, max_neighbors, num_threads,
                         static_cast<SearchMethod>(method));
  }
  return to_numpy(std::move(r.indices),
                  {static_cast<py::ssize_t>(r.rows), static_cast<py::ssize_t>(r.cols)});
}

py::tuple knn_py(const FloatArray& queries, const FloatArray& supports,
                 const IndexArray& query_lengths, const IndexArray& support_lengths, int64_t k,
                 int num_threads, int method) {
  constexpr const char* f = "knn";
  const PointsView q = points_view(queries, f, "queries");
  const PointsView s = points_view(supports, f, "supports");
  const LengthsView ql = lengths_view(query_lengths, f, "query_lengths");
  const LengthsView sl = lengths_view(support_lengths, f, "support_lengths");
  if (k < 1) throw std::invalid_argument("knn: k must be >= 1, got " + std::to_string(k));
  if (method < 0 || method > 2) {
    throw std::invalid_argument("knn: method must be 0 (auto), 1 (tree) or 2 (grid), got " +
                                std::to_string(method));
  }
  const auto nq = static_cast<py::ssize_t>(q.rows);
  py::array_t<int64_t> idx({nq, static_cast<py::ssize_t>(k)});
  py::array_t<float> d2({nq, static_cast<py::ssize_t>(k)});
  int64_t* pi = idx.mutable_data();
  float* pd = d2.mutable_data();
  {
    py::gil_scoped_release release;
    knn(q, s, ql, sl, k, num_threads, pi, pd, static_cast<SearchMethod>(method));
  }
  return py::make_tuple(idx, d2);
}

}  // namespace

void bind_ops(py::module_& m) {
  using namespace pybind11::literals;
  m.def("grid_subsample", &grid_subsample_py, "points"_a, "lengths"_a, "voxel_size"_a,
        "num_threads"_a = 0,
        "(N,3) f32, (B,) i64, voxel -> ((M,3) f32, (B,) i64); see oaaformer.ops.grid_subsample");
  m.def("radius_neighbors", &radius_neighbors_py, "queries"_a, "supports"_a, "query_lengths"_a,
        "support_lengths"_a, "radius"_a, "max_neighbors"_a, "num_threads"_a = 0, "method"_a = 0,
        "-> (Nq,K) i64 padded with Ns; see oaaformer.ops.radius_neighbors. method (tests): "
        "0 auto, 1 kd-tree, 2 cell grid");
  m.def("knn", &knn_py, "queries"_a, "supports"_a, "query_lengths"_a, "support_lengths"_a, "k"_a,
        "num_threads"_a = 0, "method"_a = 0,
        "-> ((Nq,k) i64, (Nq,k) f32); see oaaformer.ops.knn. method (tests): 0 auto, 1 kd-tree, "
        "2 grid");
}

}  // namespace oaaformer::bindings

// pybind11 glue for the KPConv neighbour aggregation and max-pooling
// (oaaformer/modules/kpconv/kpconv.py calls it for CPU inference). float32 or float64 (all arrays
// of one dtype); the GIL is released while the kernel runs; errors surface as ValueError.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <stdexcept>
#include <string>

#include "bindings.h"
#include "checks.h"
#include "oaaformer/kpconv.h"

namespace oaaformer::bindings {

namespace {

template <class T>
using Arr = py::array_t<T, py::array::c_style | py::array::forcecast>;

void check_2d(const py::array& a, py::ssize_t cols, const char* arg,
              const char* func = "kpconv_aggregate") {
  if (a.ndim() != 2 || (cols >= 0 && a.shape(1) != cols)) {
    throw std::invalid_argument(
        std::string(func) + ": " + arg + " must be 2-d" +
        (cols >= 0 ? " with " + std::to_string(cols) + " columns" : std::string()));
  }
}

template <class T>
py::tuple aggregate(const Arr<T>& q_points, const Arr<T>& s_points, const Arr<T>& feats,
                    const Arr<T>& feat_sums, const IndexArray& neighbors,
                    const Arr<T>& kernel_points, double sigma, int num_threads) {
  check_2d(q_points, 3, "q_points");
  check_2d(s_points, 3, "s_points");
  check_2d(feats, -1, "feats");
  check_2d(neighbors, -1, "neighbors");
  check_2d(kernel_points, 3, "kernel_points");
  const Index nq = q_points.shape(0), ns = s_points.shape(0), c = feats.shape(1),
              h = neighbors.shape(1), k = kernel_points.shape(0);
  if (feats.shape(0) != ns || feat_sums.ndim() != 1 || feat_sums.shape(0) != ns) {
    throw std::invalid_argument(
        "kpconv_aggregate: feats must be (Ns, C) and feat_sums (Ns,) for Ns = " +
        std::to_string(ns) + " support points");
  }
  if (neighbors.shape(0) != nq) {
    throw std::invalid_argument("kpconv_aggregate: neighbors must have one row per query");
  }
  py::array_t<T> out(
      {static_cast<py::ssize_t>(nq), static_cast<py::ssize_t>(k), static_cast<py::ssize_t>(c)});
  py::array_t<int64_t> count({static_cast<py::ssize_t>(nq)});
  T* po = out.mutable_data();
  int64_t* pc = count.mutable_data();
  {
    py::gil_scoped_release release;
    kpconv_aggregate<T>(q_points.data(), nq, s_points.data(), feats.data(), feat_sums.data(), ns, c,
                        neighbors.data(), h, kernel_points.data(), k, sigma, po, pc, num_threads);
  }
  return py::make_tuple(out, count);
}

template <class T>
py::array_t<T> neighbor_max_py(const Arr<T>& feats, const IndexArray& neighbors, int num_threads) {
  check_2d(feats, -1, "feats", "neighbor_max");
  check_2d(neighbors, -1, "neighbors", "neighbor_max");
  const Index ns = feats.shape(0), c = feats.shape(1), nq = neighbors.shape(0),
              h = neighbors.shape(1);
  py::array_t<T> out({static_cast<py::ssize_t>(nq), static_cast<py::ssize_t>(c)});
  T* po = out.mutable_data();
  {
    py::gil_scoped_release release;
    neighbor_max<T>(feats.data(), ns, c, neighbors.data(), nq, h, po, num_threads);
  }
  return out;
}

template <class T>
py::array_t<T> table_lookup_py(const Arr<T>& rho, const Arr<T>& alpha, const Arr<T>& t_d,
                               const Arr<T>& t_a, double inv_d, double inv_a, int reduction,
                               int num_threads, const py::object& out_arg) {
  constexpr const char* f = "embedding_table_lookup";
  check_2d(alpha, -1, "alpha", f);
  check_2d(t_d, -1, "t_d", f);
  check_2d(t_a, t_d.shape(1), "t_a", f);
  const Index n = alpha.shape(0), k = alpha.shape(1), d = t_d.shape(1);
  if (rho.ndim() != 1 || rho.shape(0) != n) {
    throw std::invalid_argument("embedding_table_lookup: rho must be (N,) for alpha (N, k)");
  }
  py::array_t<T> out;
  if (out_arg.is_none()) {
    out = py::array_t<T>({static_cast<py::ssize_t>(n), static_cast<py::ssize_t>(d)});
  } else {
    // written in place: a converted copy would silently drop the result, so no conversion
    if (!py::isinstance<py::array>(out_arg)) {
      throw std::invalid_argument("embedding_table_lookup: out must be a numpy array or None");
    }
    auto arr = py::reinterpret_borrow<py::array>(out_arg);
    const bool ok = arr.dtype().is(py::dtype::of<T>()) && arr.ndim() == 2 && arr.shape(0) == n &&
                    arr.shape(1) == d && (arr.flags() & py::array::c_style) && arr.writeable();
    if (!ok) {
      throw std::invalid_argument(
          "embedding_table_lookup: out must be a writeable C-contiguous (N, d) array of the "
          "tables' dtype");
    }
    out = py::reinterpret_borrow<py::array_t<T>>(out_arg);
  }
  T* po = out.mutable_data();
  {
    py::gil_scoped_release release;
    embedding_table_lookup<T>(rho.data(), alpha.data(), n, k, t_d.data(), t_d.shape(0), t_a.data(),
                              t_a.shape(0), d, inv_d, inv_a, reduction, po, num_threads);
  }
  return out;
}

}  // namespace

void bind_kpconv(py::module_& m) {
  using namespace pybind11::literals;
  const char* doc =
      "(Nq,3) q, (Ns,3) s, (Ns,C) feats, (Ns,) feat sums, (Nq,H) i64 neighbours (pad Ns), (K,3) "
      "kernel "
      "points, sigma -> ((Nq,K,C) influence-weighted sums, (Nq,) i64 counts); see "
      "oaaformer/modules/kpconv/kpconv.py";
  m.def("kpconv_aggregate", &aggregate<float>, "q_points"_a, "s_points"_a, "feats"_a, "feat_sums"_a,
        "neighbors"_a, "kernel_points"_a, "sigma"_a, "num_threads"_a = 0, doc);
  m.def("kpconv_aggregate_f64", &aggregate<double>, "q_points"_a, "s_points"_a, "feats"_a,
        "feat_sums"_a, "neighbors"_a, "kernel_points"_a, "sigma"_a, "num_threads"_a = 0, doc);
  const char* doc_max =
      "(Ns,C) feats, (Nq,H) i64 neighbours (pad Ns = a zero row in the max) -> (Nq,C) max; see "
      "oaaformer/modules/kpconv/blocks.py maxpool";
  m.def("neighbor_max", &neighbor_max_py<float>, "feats"_a, "neighbors"_a, "num_threads"_a = 0,
        doc_max);
  m.def("neighbor_max_f64", &neighbor_max_py<double>, "feats"_a, "neighbors"_a, "num_threads"_a = 0,
        doc_max);
  const char* doc_table =
      "(N,) rho, (N,k) alpha, (G_d,d) t_d, (G_a,d) t_a, inv_d, inv_a, reduction (0 max, 1 mean), "
      "threads, optional (N,d) out written in place -> (N,d) "
      "interpolated structure embedding; see oaaformer/modules/geotransformer/embedding.py";
  m.def("embedding_table_lookup", &table_lookup_py<float>, "rho"_a, "alpha"_a, "t_d"_a, "t_a"_a,
        "inv_d"_a, "inv_a"_a, "reduction"_a, "num_threads"_a = 0, "out"_a = py::none(), doc_table);
  m.def("embedding_table_lookup_f64", &table_lookup_py<double>, "rho"_a, "alpha"_a, "t_d"_a,
        "t_a"_a, "inv_d"_a, "inv_a"_a, "reduction"_a, "num_threads"_a = 0, "out"_a = py::none(),
        doc_table);
}

}  // namespace oaaformer::bindings

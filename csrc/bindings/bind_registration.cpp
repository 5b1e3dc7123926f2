// pybind11 glue of the pose estimators: weighted_svd and fsr_register.
// Shapes are checked here, values (finiteness, ranges) by the core; std::invalid_argument
// becomes ValueError. The GIL is released while the kernels run.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <optional>
#include <stdexcept>
#include <string>

#include "bindings.h"
#include "checks.h"
#include "oaaformer/fsr.h"
#include "oaaformer/svd.h"

namespace oaaformer::bindings {

namespace {

namespace py = pybind11;
using DoubleArray = py::array_t<double, py::array::c_style | py::array::forcecast>;

std::string shape_of(const py::array& a) {
  std::string s = "(";
  for (py::ssize_t d = 0; d < a.ndim(); ++d) {
    s += std::to_string(a.shape(d));
    if (d + 1 < a.ndim() || a.ndim() == 1) s += ",";
    if (d + 1 < a.ndim()) s += " ";
  }
  return s + ")";
}

[[noreturn]] void bad_shape(const char* func, const char* arg, const char* expected,
                            const py::array& a) {
  throw std::invalid_argument(std::string(func) + ": " + arg + " must be " + expected +
                              ", got shape " + shape_of(a));
}

py::tuple weighted_svd_py(const DoubleArray& src, const DoubleArray& ref,
                          const std::optional<DoubleArray>& weights, double eps, int num_threads) {
  constexpr const char* f = "weighted_svd";
  if (src.ndim() != 3 || src.shape(2) != 3) bad_shape(f, "src", "(B, N, 3)", src);
  const Index B = src.shape(0), n = src.shape(1);
  if (ref.ndim() != 3 || ref.shape(0) != B || ref.shape(1) != n || ref.shape(2) != 3) {
    bad_shape(f, "ref", "(B, N, 3) like src", ref);
  }
  const double* w = nullptr;
  if (weights) {
    if (weights->ndim() != 2 || weights->shape(0) != B || weights->shape(1) != n) {
      bad_shape(f, "weights", "(B, N) like src", *weights);
    }
    w = weights->data();
  }
  py::array_t<double> T({static_cast<py::ssize_t>(B), py::ssize_t(4), py::ssize_t(4)});
  py::array_t<bool> ok(static_cast<py::ssize_t>(B));
  {
    py::gil_scoped_release release;
    static_assert(sizeof(bool) == 1, "bool must be one byte");
    weighted_svd_batched(src.data(), ref.data(), w, B, n, eps, num_threads, T.mutable_data(),
                         reinterpret_cast<uint8_t*>(ok.mutable_data()));
  }
  return py::make_tuple(T, ok);
}

FsrSeedScore parse_seed_score(const std::string& s) {
  if (s == "eig_conf") return FsrSeedScore::EigConf;
  if (s == "eig") return FsrSeedScore::Eig;
  if (s == "conf") return FsrSeedScore::Conf;
  throw std::invalid_argument("fsr: seed_score must be 'eig_conf', 'eig' or 'conf', got '" + s +
                              "'");
}

FsrKnnSpace parse_knn_space(const std::string& s) {
  if (s == "compat") return FsrKnnSpace::Compat;
  if (s == "xyz") return FsrKnnSpace::Xyz;
  if (s == "score") return FsrKnnSpace::Score;
  throw std::invalid_argument("fsr: knn_space must be 'compat', 'xyz' or 'score', got '" + s + "'");
}

template <class T>
py::array_t<T> vec_to_numpy(std::vector<T>&& v, std::vector<py::ssize_t> shape) {
  return to_numpy<T>(std::move(v), std::move(shape));
}

py::dict fsr_py(const DoubleArray& src, const DoubleArray& ref,
                const std::optional<DoubleArray>& scores,
                const std::optional<FloatArray>& src_feats,
                const std::optional<FloatArray>& ref_feats, double acceptance_radius,
                double compat_radius, double nms_radius, double seed_ratio, Index k, double sigma_s,
                int refine_steps, const std::string& seed_score, const std::string& knn_space,
                int power_iterations, double power_tol, bool cm_zero_diag, bool cm_length,
                Index max_corr, Index spectral_max, double svd_eps, int num_threads,
                bool return_hypotheses) {
  constexpr const char* f = "fsr";
  if (src.ndim() != 2 || src.shape(1) != 3) bad_shape(f, "src_corr", "(N, 3)", src);
  const Index n = src.shape(0);
  if (ref.ndim() != 2 || ref.shape(0) != n || ref.shape(1) != 3) {
    bad_shape(f, "ref_corr", "(N, 3) with N = len(src_corr)", ref);
  }
  const double* z = nullptr;
  if (scores) {
    if (scores->ndim() != 1 || scores->shape(0) != n) {
      bad_shape(f, "scores", "(N,) with N = len(src_corr)", *scores);
    }
    z = scores->data();
  }
  if (src_feats.has_value() != ref_feats.has_value()) {
    throw std::invalid_argument("fsr: src_feats and ref_feats must both be given or both None");
  }
  const float* fs = nullptr;
  const float* fr = nullptr;
  Index dim = 0;
  if (src_feats) {
    if (src_feats->ndim() != 2 || src_feats->shape(0) != n) {
      bad_shape(f, "src_feats", "(N, D) with N = len(src_corr)", *src_feats);
    }
    dim = src_feats->shape(1);
    if (ref_feats->ndim() != 2 || ref_feats->shape(0) != n || ref_feats->shape(1) != dim) {
      bad_shape(f, "ref_feats", "(N, D) like src_feats", *ref_feats);
    }
    if (dim > 0) fs = src_feats->data(), fr = ref_feats->data();
  }
  FsrOptions o;
  o.acceptance_radius = acceptance_radius;
  o.compat_radius = compat_radius;
  o.nms_radius = nms_radius;
  o.seed_ratio = seed_ratio;
  o.k = k;
  o.sigma_s = sigma_s;
  o.refine_steps = refine_steps;
  o.seed_score = parse_seed_score(seed_score);
  o.knn_space = parse_knn_space(knn_space);
  o.power_iterations = power_iterations;
  o.power_tol = power_tol;
  o.cm_zero_diag = cm_zero_diag;
  o.cm_length = cm_length;
  o.max_corr = max_corr;
  o.spectral_max = spectral_max;
  o.svd_eps = svd_eps;
  o.num_threads = num_threads;
  o.return_hypotheses = return_hypotheses;
  FsrResult r;
  {
    py::gil_scoped_release release;
    r = fsr_register(src.data(), ref.data(), n, z, fs, fr, dim, o);
  }
  py::dict out;
  py::array_t<double> T({py::ssize_t(4), py::ssize_t(4)});
  Eigen::Map<Eigen::Matrix<double, 4, 4, Eigen::RowMajor>>(T.mutable_data()) = r.transform;
  out["transform"] = T;
  out["status"] = r.status;
  out["message"] = r.message;
  out["num_correspondences"] = r.num_correspondences;
  out["num_used"] = r.num_used;
  out["num_inliers"] = r.num_inliers;
  const auto S = static_cast<py::ssize_t>(r.seed_idx.size());
  const auto nk = static_cast<py::ssize_t>(r.k_used);
  out["inlier_mask"] =
      vec_to_numpy(std::move(r.inlier_mask), {static_cast<py::ssize_t>(n)}).attr("astype")("bool");
  out["used_idx"] = vec_to_numpy(std::move(r.used_idx), {static_cast<py::ssize_t>(r.num_used)});
  out["seed_idx"] = vec_to_numpy(std::move(r.seed_idx), {S});
  out["hyp_inliers"] = vec_to_numpy(std::move(r.hyp_inliers), {S});
  out["best_seed"] = r.best_seed;
  out["refine_iterations"] = r.refine_iterations;
  out["k_used"] = r.k_used;
  const auto nc = static_cast<py::ssize_t>(r.confidence.size());
  out["confidence"] = vec_to_numpy(std::move(r.confidence), {nc});
  const auto ns = static_cast<py::ssize_t>(r.spectral.size());
  out["spectral"] = vec_to_numpy(std::move(r.spectral), {ns});
  if (return_hypotheses) {
    out["hypotheses"] = vec_to_numpy(std::move(r.hypotheses), {S, 4, 4});
    out["hypothesis_ok"] = vec_to_numpy(std::move(r.hypothesis_ok), {S}).attr("astype")("bool");
    out["consensus"] = vec_to_numpy(std::move(r.consensus), {S, nk});
    out["consensus_weights"] = vec_to_numpy(std::move(r.consensus_weights), {S, nk});
  }
  return out;
}

}  // namespace

void bind_registration(py::module_& m) {
  namespace py = pybind11;
  using namespace pybind11::literals;
  m.def("weighted_svd", &weighted_svd_py, "src"_a, "ref"_a, "weights"_a = py::none(),
        "eps"_a = kSvdEps, "num_threads"_a = 0,
        "Batched weighted Kabsch: (B,N,3) f64 x2, (B,N) | None -> (T (B,4,4), ok (B,)).");
  m.def("fsr_register", &fsr_py, "src"_a, "ref"_a, "scores"_a = py::none(),
        "src_feats"_a = py::none(), "ref_feats"_a = py::none(), "acceptance_radius"_a = 0.1,
        "compat_radius"_a = 0.0, "nms_radius"_a = -1.0, "seed_ratio"_a = 0.3, "k"_a = 20,
        "sigma_s"_a = 10.0, "refine_steps"_a = 5, "seed_score"_a = "eig_conf",
        "knn_space"_a = "compat", "power_iterations"_a = 10, "power_tol"_a = 1e-6,
        "cm_zero_diag"_a = false, "cm_length"_a = true, "max_corr"_a = 5000,
        "spectral_max"_a = 1000, "svd_eps"_a = kSvdEps, "num_threads"_a = 0,
        "return_hypotheses"_a = false,
        "FSR (paper Section 3.4); returns a dict (see oaaformer.registration.fsr).");
}

}  // namespace oaaformer::bindings

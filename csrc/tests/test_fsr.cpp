// FSR: exact recovery with 90% outliers, thread invariance, every spectral and
// consensus variant, hypotheses == single weighted SVDs, status codes and input validation.
#include <Eigen/Dense>
#include <cmath>
#include <random>
#include <vector>

#include "oaaformer/fsr.h"
#include "oaaformer/svd.h"
#include "test_util.h"

using oaaformer::FsrOptions;
using oaaformer::FsrResult;
using oaaformer::Index;

namespace {

struct Problem {
  std::vector<double> src, ref, z;
  std::vector<float> fs, fr;
  Eigen::Matrix4d T = Eigen::Matrix4d::Identity();
  Index n = 0, inliers = 0;
};

// Scene-like problem: n correspondences in a 3 m box, the first `inliers` exact (ref = T src),
// the others random ref points; scores and 8-d features informative but noisy.
Problem make_problem(unsigned seed, Index n, double ratio) {
  std::mt19937 g(seed);
  std::uniform_real_distribution<double> u(0.0, 3.0), u01(0.0, 1.0);
  std::normal_distribution<double> nd;
  Problem p;
  p.n = n;
  p.inliers = static_cast<Index>(std::round(ratio * n));
  Eigen::Quaterniond q(nd(g), nd(g), nd(g), nd(g));
  p.T.topLeftCorner<3, 3>() = q.normalized().toRotationMatrix();
  p.T.topRightCorner<3, 1>() = Eigen::Vector3d(u(g), u(g), u(g));
  p.src.resize(3 * n), p.ref.resize(3 * n), p.z.resize(n), p.fs.resize(8 * n), p.fr.resize(8 * n);
  for (Index i = 0; i < n; ++i) {
    const Eigen::Vector3d a(u(g), u(g), u(g));
    Eigen::Vector3d b = p.T.topLeftCorner<3, 3>() * a + p.T.topRightCorner<3, 1>();
    const bool in = i < p.inliers;
    if (!in) b = Eigen::Vector3d(u(g), u(g), u(g));
    for (int d = 0; d < 3; ++d) p.src[3 * i + d] = a[d], p.ref[3 * i + d] = b[d];
    p.z[i] = in ? 0.3 + 0.7 * u01(g) : 0.7 * u01(g);
    for (int d = 0; d < 8; ++d) {
      const float f = static_cast<float>(nd(g));
      p.fs[8 * i + d] = f;
      p.fr[8 * i + d] = in ? f + 0.1f * static_cast<float>(nd(g)) : static_cast<float>(nd(g));
    }
  }
  return p;
}

double max_abs(const Eigen::Matrix4d& a, const Eigen::Matrix4d& b) {
  return (a - b).cwiseAbs().maxCoeff();
}

FsrResult run(const Problem& p, const FsrOptions& o, bool scores = true, bool feats = true) {
  return oaaformer::fsr_register(p.src.data(), p.ref.data(), p.n, scores ? p.z.data() : nullptr,
                                 feats ? p.fs.data() : nullptr, feats ? p.fr.data() : nullptr,
                                 feats ? 8 : 0, o);
}

bool same(const FsrResult& a, const FsrResult& b) {
  return a.transform == b.transform && a.seed_idx == b.seed_idx && a.hyp_inliers == b.hyp_inliers &&
         a.inlier_mask == b.inlier_mask && a.status == b.status && a.best_seed == b.best_seed &&
         a.spectral == b.spectral;
}

}  // namespace

int main() {
  // 1. Exact recovery, noise-free inliers, 90% outliers, with and without scores/features.
  {
    const Problem p = make_problem(1, 600, 0.1);
    FsrOptions o;
    for (int variant = 0; variant < 4; ++variant) {
      const FsrResult r = run(p, o, variant & 1, variant & 2);
      OAA_CHECK(r.status == 0);
      OAA_CHECK_NEAR(max_abs(r.transform, p.T), 0.0, 1e-5);
      Index true_in = 0;
      for (Index i = 0; i < p.inliers; ++i) true_in += r.inlier_mask[i];
      OAA_CHECK(true_in == p.inliers);
      OAA_CHECK(r.num_inliers >= p.inliers && r.num_inliers < p.inliers + 10);
      OAA_CHECK(!r.seed_idx.empty() &&
                static_cast<Index>(r.seed_idx.size()) <= static_cast<Index>(std::ceil(0.3 * 600)));
    }
  }
  // 2. 1 thread == 2 threads, bit for bit, on every code path (dense, Nystrom, blockwise).
  {
    const Problem p = make_problem(2, 1500, 0.1);
    for (Index smax : {Index(0), Index(300), Index(5000)}) {
      for (int ks = 0; ks < 3; ++ks) {
        FsrOptions o;
        o.spectral_max = smax;
        o.knn_space = static_cast<oaaformer::FsrKnnSpace>(ks);
        o.num_threads = 1;
        const FsrResult a = run(p, o);
        o.num_threads = 2;
        const FsrResult b = run(p, o);
        OAA_CHECK(same(a, b));
        OAA_CHECK(a.status == 0);
        if (ks == 0) OAA_CHECK_NEAR(max_abs(a.transform, p.T), 0.0, 1e-5);
      }
    }
    // without scores (spectral confidence), Nystrom over the stride anchors
    FsrOptions o;
    o.spectral_max = 400;
    o.num_threads = 1;
    const FsrResult a = run(p, o, false, false);
    o.num_threads = 2;
    const FsrResult b = run(p, o, false, false);
    OAA_CHECK(same(a, b));
    OAA_CHECK_NEAR(max_abs(a.transform, p.T), 0.0, 1e-5);
  }
  // 3. The blockwise exact spectral step (N > 8000, M recomputed per matvec) recovers too.
  {
    const Problem p = make_problem(3, 8100, 0.3);
    FsrOptions o;
    o.spectral_max = 0;
    o.max_corr = 0;
    o.power_iterations = 3;  // keeps the sanitizer build fast; 30% inliers need few steps
    const FsrResult r = run(p, o);
    OAA_CHECK(r.status == 0 && r.num_used == 8100);
    OAA_CHECK_NEAR(max_abs(r.transform, p.T), 0.0, 1e-5);
  }
  // 4. Hypotheses == weighted SVD of each consensus set with its weights (batched == single).
  {
    const Problem p = make_problem(4, 400, 0.2);
    FsrOptions o;
    o.return_hypotheses = true;
    const FsrResult r = run(p, o);
    const Index S = static_cast<Index>(r.seed_idx.size()), k = r.k_used;
    OAA_CHECK(k == 20 && static_cast<Index>(r.hypotheses.size()) == 16 * S);
    bool all_same = true;
    for (Index t = 0; t < S; ++t) {
      const auto f =
          oaaformer::weighted_svd(p.src.data(), p.ref.data(), r.consensus_weights.data() + t * k, k,
                                  1e-5, r.consensus.data() + t * k);
      const Eigen::Matrix4d M = f.matrix();
      for (int e = 0; e < 16; ++e)
        all_same = all_same && M(e / 4, e % 4) == r.hypotheses[16 * t + e];
      OAA_CHECK(r.consensus[t * k] == r.seed_idx[t]);  // the seed ranks first in its set
    }
    OAA_CHECK(all_same);
  }
  // 5. max_corr keeps the top scores; the inlier mask still covers every input row.
  {
    const Problem p = make_problem(5, 900, 0.2);
    FsrOptions o;
    o.max_corr = 300;
    const FsrResult r = run(p, o);
    OAA_CHECK(r.num_used == 300 && static_cast<Index>(r.inlier_mask.size()) == 900);
    OAA_CHECK_NEAR(max_abs(r.transform, p.T), 0.0, 1e-5);
    OAA_CHECK(r.num_inliers >= p.inliers);
  }
  // 6. k > N uses N; seed_score and refine variants run.
  {
    const Problem p = make_problem(6, 12, 0.75);
    FsrOptions o;
    o.k = 50;
    const FsrResult r = run(p, o);
    OAA_CHECK(r.k_used == 12 && r.status == 0);
    OAA_CHECK_NEAR(max_abs(r.transform, p.T), 0.0, 1e-5);
    const Problem q = make_problem(7, 500, 0.3);
    for (int ss = 0; ss < 3; ++ss) {
      FsrOptions o2;
      o2.seed_score = static_cast<oaaformer::FsrSeedScore>(ss);
      o2.refine_steps = ss;  // 0 = the paper's literal form
      o2.cm_length = ss != 1;
      const FsrResult r2 = run(q, o2);
      OAA_CHECK(r2.status == 0);
      OAA_CHECK_NEAR(max_abs(r2.transform, q.T), 0.0, 1e-5);
      if (ss == 0) OAA_CHECK(r2.refine_iterations == 0);
    }
  }
  // 7. Status codes: N < 3, all-zero scores, collinear / coincident points -> identity, status 2.
  {
    const Problem p = make_problem(8, 50, 0.5);
    FsrOptions o;
    const FsrResult two =
        oaaformer::fsr_register(p.src.data(), p.ref.data(), 2, nullptr, nullptr, nullptr, 0, o);
    OAA_CHECK(two.status == 2 && two.transform == Eigen::Matrix4d::Identity());
    OAA_CHECK(two.inlier_mask.size() == 2 && two.num_inliers == 0);
    const FsrResult none =
        oaaformer::fsr_register(nullptr, nullptr, 0, nullptr, nullptr, nullptr, 0, o);
    OAA_CHECK(none.status == 2);
    std::vector<double> zeros(50, 0.0);
    const FsrResult z0 = oaaformer::fsr_register(p.src.data(), p.ref.data(), 50, zeros.data(),
                                                 nullptr, nullptr, 0, o);
    OAA_CHECK(z0.status == 2 && z0.transform == Eigen::Matrix4d::Identity());
    std::vector<double> line(150), same_pt(150, 1.0);
    for (int i = 0; i < 50; ++i)
      line[3 * i] = 0.01 * i, line[3 * i + 1] = 0.02 * i, line[3 * i + 2] = 0;
    for (const auto* pts : {&line, &same_pt}) {
      const FsrResult d =
          oaaformer::fsr_register(pts->data(), pts->data(), 50, nullptr, nullptr, nullptr, 0, o);
      OAA_CHECK(d.status == 2 && d.transform == Eigen::Matrix4d::Identity());
      OAA_CHECK(!d.message.empty());
    }
  }
  // 8. Bad input throws std::invalid_argument naming the argument.
  {
    Problem p = make_problem(9, 30, 0.5);
    FsrOptions o;
    auto call = [&](const FsrOptions& oo) { return run(p, oo); };
    p.src[4] = std::nan("");
    OAA_CHECK_THROWS(call(o), "src_corr must have finite values");
    p.src[4] = 0.5;
    p.ref[7] = INFINITY;
    OAA_CHECK_THROWS(call(o), "ref_corr must have finite values");
    p.ref[7] = 0.5;
    p.z[3] = -1.0;
    OAA_CHECK_THROWS(call(o), "scores must be >= 0");
    p.z[3] = std::nan("");
    OAA_CHECK_THROWS(call(o), "scores must have finite values");
    p.z[3] = 0.5;
    p.fr[11] = std::nan("");
    OAA_CHECK_THROWS(call(o), "ref_feats must have finite values");
    p.fr[11] = 0.5f;
    FsrOptions bad = o;
    bad.k = 2;
    OAA_CHECK_THROWS(call(bad), "k must be >= 3");
    bad = o, bad.seed_ratio = 0.0;
    OAA_CHECK_THROWS(call(bad), "seed_ratio");
    bad = o, bad.acceptance_radius = -0.1;
    OAA_CHECK_THROWS(call(bad), "acceptance_radius");
    bad = o, bad.acceptance_radius = NAN;
    OAA_CHECK_THROWS(call(bad), "acceptance_radius");
    bad = o, bad.power_iterations = 0;
    OAA_CHECK_THROWS(call(bad), "power_iterations");
    bad = o, bad.seed_score = static_cast<oaaformer::FsrSeedScore>(7);
    OAA_CHECK_THROWS(call(bad), "seed_score");
    OAA_CHECK_THROWS(oaaformer::fsr_register(p.src.data(), p.ref.data(), 30, nullptr, p.fs.data(),
                                             nullptr, 8, o),
                     "src_feats and ref_feats");
  }
  return oaaformer_test::finish("test_fsr");
}

// FSR, the feature-similarity-based efficient registration of OAAFormer (paper Section 3.4),
// step by step; see fsr.cpp for the deviations from the paper's text (all of them options).
//
// Input: N correspondences (src_i, ref_i) as (N, 3) float64, optional confidences z (N,) >= 0
// and optional features of both endpoints (N, D) float32. Output: the 4x4 transform mapping src
// onto ref. Pipeline:
//   0. if N > max_corr: keep the top max_corr by z (without z: by spectral confidence);
//   1. spatial compatibility M_ij = max(0, 1 - (|p_i-p_j| - |q_i-q_j|)^2 / d_c^2), M_ii = 0,
//      float32;
//   2. v = leading eigenvector of M (power iteration); seed score s = v * z (eig_conf), v (eig)
//      or z (conf); without z, z := v / max v ("confidence from spectral matching");
//   3. radius NMS on the source points (R = nms_radius): local maxima of s in decreasing s,
//      up to N_s = ceil(seed_ratio * N);
//   4. consensus set of each seed: its k' = min(k, N) best correspondences ranked by M_{s,j}
//      (M_ss = +inf), ties by larger z then lower index (knn_space compat); or the source-point
//      kNN (xyz) or the nearest z (score);
//   5. CM = feature-similarity term min(D_a, D_b) (D = sigmoid(((1 - d/max d) - mean) sigma_s),
//      d_j = |f_src_j - f_ref_j|^2) times the length-consistency term of the set (diagonal 1);
//      without features the length term alone;
//   6. w = |leading eigenvector of CM|, weighted SVD on the set -> one hypothesis per seed;
//   7. hypothesis with most |R p_j + t - q_j| < tau_a over all N; ties: larger inlier sum of z,
//      then the earlier seed; degenerate hypotheses score -1;
//   8. refine_steps weighted SVDs on all of C with weights z * [residual < tau_a], stopping when
//      the inlier set no longer changes;
//   9. status 0 ok; 1 all hypotheses degenerate -> weighted SVD on all of C with weights z;
//      2 nothing usable (N < 3, all z == 0, degenerate geometry) -> identity.
// All work is split per row / per seed, so results are identical for every thread count.
#pragma once
#include <Eigen/Core>
#include <string>
#include <vector>

#include "oaaformer/types.h"

namespace oaaformer {

enum class FsrSeedScore { EigConf = 0, Eig = 1, Conf = 2 };
enum class FsrKnnSpace { Compat = 0, Xyz = 1, Score = 2 };

struct FsrOptions {
  double acceptance_radius = 0.1;  // tau_a (m)
  double compat_radius = 0.0;      // d_c; <= 0 means acceptance_radius
  double nms_radius = -1.0;        // R; < 0 means acceptance_radius (0: every point is a maximum)
  double seed_ratio = 0.3;         // N_s = ceil(seed_ratio * N), in (0, 1]
  Index k = 20;                    // consensus-set size (>= 3; k > N uses N)
  double sigma_s = 10.0;           // sigmoid sensitivity of the feature term
  int refine_steps = 5;            // 0: the paper's literal form (no refinement)
  FsrSeedScore seed_score = FsrSeedScore::EigConf;
  FsrKnnSpace knn_space = FsrKnnSpace::Compat;
  int power_iterations = 10;
  double power_tol = 1e-6;
  bool cm_zero_diag = false;       // the diagonal of CM is kept by default
  bool cm_length = true;           // CM includes the length-consistency term (fsr.cpp)
  Index max_corr = 5000;           // <= 0: use every correspondence
  Index spectral_max = 1000;       // exact spectral step up to this N; beyond: Nystrom (fsr.cpp)
  double svd_eps = 1e-5;           // weighted-SVD normaliser (svd.h)
  int num_threads = 0;             // <= 0: all hardware threads
  bool return_hypotheses = false;  // fill FsrResult::hypotheses / consensus / consensus_weights
};

struct FsrResult {
  Eigen::Matrix4d transform = Eigen::Matrix4d::Identity();
  int status = 2;                    // 0 ok, 1 fallback weighted SVD, 2 identity (failed)
  std::string message;               // human-readable reason for status != 0 ("" when ok)
  Index num_correspondences = 0;     // N given
  Index num_used = 0;                // after max_corr
  Index num_inliers = 0;             // over all N with the final transform (double precision)
  std::vector<uint8_t> inlier_mask;  // (N,)
  std::vector<Index> used_idx;       // (num_used,) rows of the input that were used
  std::vector<Index> seed_idx;       // (N_s,) input rows of the seeds, in seed order
  std::vector<Index> hyp_inliers;    // (N_s,) inlier count per hypothesis (-1: degenerate)
  Index best_seed = -1;              // position in seed_idx of the winning hypothesis
  int refine_iterations = 0;         // weighted SVDs run by the refinement
  Index k_used = 0;                  // consensus-set size k'
  std::vector<double> confidence;    // (num_used,) z used (given scores or v / max v)
  std::vector<double> spectral;      // (num_used,) v (empty when seed_score == conf with z)
  // Filled only with return_hypotheses: (N_s, 4, 4) row-major, (N_s, k') input rows, weights.
  std::vector<double> hypotheses;
  std::vector<Index> consensus;
  std::vector<double> consensus_weights;
  std::vector<uint8_t> hypothesis_ok;
};

// src, ref: (n, 3) row-major float64; scores: (n,) or nullptr; src_feats, ref_feats: (n, dim)
// row-major float32, or nullptr with dim == 0. Throws std::invalid_argument naming the argument
// on non-finite values, negative scores or out-of-range options.
FsrResult fsr_register(const double* src, const double* ref, Index n, const double* scores,
                       const float* src_feats, const float* ref_feats, Index dim,
                       const FsrOptions& options);

}  // namespace oaaformer

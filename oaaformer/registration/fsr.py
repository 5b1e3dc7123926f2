"""FSR, OAAFormer's feature-similarity-based efficient registration (paper Section 3.4),
running in the C++ core (Eigen + OpenMP over seeds, SIMD pair kernels).

Steps (details and every decision in ``csrc/include/oaaformer/fsr.h`` and ``csrc/src/fsr.cpp``):
spatial compatibility ``M``; leading eigenvector ``v`` of ``M``; seed score ``v * z``; radius
NMS on the source points (``R = nms_radius``), up to ``ceil(seed_ratio * N)`` seeds; a
consensus set of the ``k`` correspondences most compatible with each seed; inside it
``CM = min(D_a, D_b) * L_ab`` (feature similarity, sigmoid with ``sigma_s``, times length
consistency); weights ``|eigvec(CM)|``; one weighted SVD per seed; the hypothesis with most
``|R p + t - q| < acceptance_radius`` wins (ties: larger inlier sum of z, then earlier seed);
``refine_steps`` weighted SVDs on its inliers.

Deviations from the paper's text (each an option; the reasons in docs/design.md, Design
decisions, and ``csrc/src/fsr.cpp``): ``spectral_max`` (exact spectral step up to 1000
correspondences, beyond it the eigenvector of 1000 anchors extended by one power step of the full
M; ``spectral_max=0`` is exact); ``cm_length`` (the feature term times the length term;
``False`` is the paper's feature term alone); scores are divided by their maximum;
hypotheses are counted with float32 residuals (final mask float64).

Without ``scores`` the confidence is ``v / max v`` (spectral matching on the correspondences);
without features ``CM`` is the length term alone.
"""

from __future__ import annotations

import math
import time
from typing import Any

from ._inputs import as_int, as_real, f32_opt, f64, f64_opt, num_threads_arg
from .result import STATUS_FAILED, RegistrationResult

__all__ = ["fsr", "SEED_SCORES", "KNN_SPACES"]

SEED_SCORES = ("eig_conf", "eig", "conf")
KNN_SPACES = ("compat", "xyz", "score")


# Below this many pair evaluations (~ N * (max seeds + spectral anchors)) FSR runs on one
# thread by default: a whole call is then ~1-15 ms on one core, and every OpenMP fork/join
# costs a thread wake-up, which on a loaded machine can take a scheduler slice (several ms).
AUTO_THREADS_MIN_WORK = 25_000_000


def _threads(num_threads, n, max_corr, seed_ratio, spectral_max, func) -> int:
    if num_threads is not None:
        return num_threads_arg(num_threads, func)
    used = min(n, max_corr) if max_corr else n
    anchors = used if not spectral_max else min(used, int(spectral_max))
    work = used * (math.ceil(float(seed_ratio) * used) + anchors)
    return num_threads_arg(None, func) if work >= AUTO_THREADS_MIN_WORK else 1


def _choice(value: Any, options, arg: str) -> str:
    if not isinstance(value, str) or value not in options:
        extra = ""
        if value == "sc2":
            extra = " (SC2-PCR's second-order variant is not part of the C++ solver)"
        raise ValueError(f"fsr: {arg} must be one of {options}, got {value!r}{extra}")
    return value


def fsr(
    src_corr,
    ref_corr,
    scores=None,
    src_feats=None,
    ref_feats=None,
    *,
    acceptance_radius: float = 0.1,
    compat_radius: float | None = None,
    max_corr: int | None = 5000,
    seed_ratio: float = 0.3,
    nms_radius: float | None = None,
    k: int = 20,
    sigma_s: float = 10.0,
    refine_steps: int = 5,
    seed_score: str = "eig_conf",
    knn_space: str = "compat",
    spectral_max: int = 1000,
    cm_length: bool = True,
    cm_zero_diag: bool = False,
    power_iterations: int = 10,
    power_tol: float = 1e-6,
    svd_eps: float = 1e-5,
    num_threads: int | None = None,
    return_hypotheses: bool = False,
) -> RegistrationResult:
    """Robust rigid transform from putative correspondences with FSR.

    Args:
        src_corr: ``(N, 3)`` source points of the correspondences (numpy or CPU torch).
        ref_corr: ``(N, 3)`` reference points, row i matched to ``src_corr[i]``.
        scores: ``(N,)`` confidences >= 0 (``Z^C``), or None: confidence from spectral
            matching. Only their ratios matter (they are divided by their maximum).
        src_feats, ref_feats: ``(N, D)`` descriptors of both endpoints (the model's
            L2-normalised fine features, or FPFH), or None: length consistency alone.
        acceptance_radius: ``tau_a`` (m): inlier radius of hypothesis selection and
            refinement (3DMatch 0.1, KITTI 0.6, ModelNet 0.1).
        compat_radius: ``d_c`` of the spatial compatibility; None = ``acceptance_radius``.
        max_corr: use the top ``max_corr`` by confidence (None or 0: all).
        seed_ratio: ``N_s = ceil(seed_ratio * N)`` seeds at most (paper: 30%).
        nms_radius: ``R`` of the seed NMS on source points; None = ``acceptance_radius``.
        k: consensus-set size (paper: 20; ``k > N`` uses N).
        sigma_s: sigmoid sensitivity of the feature-similarity term (paper: 10).
        refine_steps: weighted-SVD refinement steps on the winner's inliers (0 = the paper's
            literal form).
        seed_score: ``eig_conf`` (``v * z``), ``eig`` (``v``) or ``conf`` (``z``; skips the
            spectral step when scores are given).
        knn_space: consensus by ``compat`` (spatial compatibility with the seed), ``xyz``
            (source-point kNN) or ``score`` (nearest confidence).
        spectral_max: exact spectral step up to this N, anchor + extension beyond (0: exact).
        cm_length: include the length-consistency term in CM; False = the paper's
            feature term alone (only meaningful with features).
        cm_zero_diag: zero the diagonal of CM.
        power_iterations, power_tol: power iteration limits (SC2-PCR's 10, 1e-6).
        svd_eps: weighted-SVD normaliser (GeoTransformer's 1e-5).
        num_threads: OpenMP threads; the result is identical for every value. Default:
            one thread for problems below ``AUTO_THREADS_MIN_WORK`` pair evaluations (every
            N <= 5000 with the default options; there a call takes milliseconds and thread
            wake-ups would dominate), else ``oaaformer.ops.get_num_threads()``.
        return_hypotheses: add ``hypotheses (N_s,4,4)``, ``consensus (N_s,k)`` (input rows)
            and ``consensus_weights`` to ``details``.
    Returns:
        :class:`RegistrationResult` (``method="fsr"``). ``status`` 0 ok; 1 every hypothesis
        was degenerate and the weighted SVD of all correspondences is returned; 2 failed:
        fewer than 3 correspondences, all scores zero, or degenerate geometry (collinear /
        coincident points) -> identity, ``success=False``. ``details`` holds ``seed_idx``,
        ``hyp_inliers`` (-1 = degenerate), ``best_seed``, ``used_idx``, ``confidence``,
        ``spectral``, ``refine_iterations``, ``k_used``, ``num_used``.
    Raises:
        TypeError / ValueError (naming the argument): non-array input, wrong shapes,
        mismatched lengths, NaN/Inf values, negative scores, out-of-range options.
    """
    t0 = time.perf_counter()
    func = "fsr"
    src = f64(src_corr, func, "src_corr", (None, 3))
    n = len(src)
    ref = f64(ref_corr, func, "ref_corr", (n, 3))
    z = f64_opt(scores, func, "scores", (n,))
    if (src_feats is None) != (ref_feats is None):
        raise ValueError("fsr: src_feats and ref_feats must both be given or both be None")
    fs = f32_opt(src_feats, func, "src_feats", (n, None))
    fr = f32_opt(ref_feats, func, "ref_feats", (n, None if fs is None else fs.shape[1]))
    tau = as_real(acceptance_radius, func, "acceptance_radius")
    dc = 0.0 if compat_radius is None else as_real(compat_radius, func, "compat_radius")
    R = -1.0
    if nms_radius is not None:
        R = as_real(nms_radius, func, "nms_radius", positive=False)
        if R < 0:
            raise ValueError(f"fsr: nms_radius must be >= 0 or None, got {R}")
    mc = 0 if max_corr is None else as_int(max_corr, func, "max_corr", minimum=0)
    opts = dict(
        acceptance_radius=tau,
        compat_radius=dc,
        nms_radius=R,
        seed_ratio=as_real(seed_ratio, func, "seed_ratio"),
        k=as_int(k, func, "k", minimum=3),
        sigma_s=as_real(sigma_s, func, "sigma_s", positive=False),
        refine_steps=as_int(refine_steps, func, "refine_steps", minimum=0),
        seed_score=_choice(seed_score, SEED_SCORES, "seed_score"),
        knn_space=_choice(knn_space, KNN_SPACES, "knn_space"),
        power_iterations=as_int(power_iterations, func, "power_iterations", minimum=1),
        power_tol=as_real(power_tol, func, "power_tol", positive=False),
        cm_zero_diag=bool(cm_zero_diag),
        cm_length=bool(cm_length),
        max_corr=mc,
        spectral_max=as_int(spectral_max, func, "spectral_max", minimum=0),
        svd_eps=as_real(svd_eps, func, "svd_eps", positive=False),
        num_threads=_threads(num_threads, n, mc, seed_ratio, spectral_max, func),
        return_hypotheses=bool(return_hypotheses),
    )
    from oaaformer.ops._ext_loader import ext

    out = ext().fsr_register(src, ref, z, fs, fr, **opts)
    details = {
        key: out[key]
        for key in (
            "seed_idx",
            "hyp_inliers",
            "best_seed",
            "used_idx",
            "confidence",
            "spectral",
            "refine_iterations",
            "k_used",
            "num_used",
        )
    }
    if return_hypotheses:
        for key in ("hypotheses", "hypothesis_ok", "consensus", "consensus_weights"):
            details[key] = out[key]
    status = int(out["status"])
    return RegistrationResult(
        transform=out["transform"],
        num_inliers=out["num_inliers"],
        inlier_mask=out["inlier_mask"],
        num_hypotheses=len(out["seed_idx"]),
        num_correspondences=n,
        success=status != STATUS_FAILED,
        status=status,
        time_s=time.perf_counter() - t0,
        method="fsr",
        message=out["message"],
        details=details,
    )

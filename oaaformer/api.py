"""User-facing registration: ``register(src, ref)`` and ``register_many(pairs)``.

Two scans in, a pose out, with no dataset and no ground truth::

    import oaaformer
    res = oaaformer.register("scan_a.ply", "scan_b.ply")      # the bundled indoor weights
    res.transform       # (4, 4) float64: ref ~= src @ R.T + t
    print(res.summary())

The inputs are read, checked and brought to the model's units and spacing by
:mod:`oaaformer.prepare` (what it did is reported in ``res.preprocessing`` and as warnings); the
model comes from :func:`oaaformer.pretrained.load_model`; the success flag is
:func:`oaaformer.registration.confidence.success_signal`.

Warnings are issued as each pair is prepared, before the network runs. A pair that fails the
units check, or whose clouds are smaller than the inlier radius (every pose would then look
consistent), always gets ``success=False``.

The network always runs in eval mode under ``torch.inference_mode``; the estimate depends only on
the inputs (no ground truth is read).

This module also re-exports the names of the API's other modules (``load_model``,
``bundled_weights``, ``as_points``, ``run_demo``, ...), so that ``oaaformer.api`` stays one import.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from .demo import demo_pair, run_demo
from .errors import OAAFormerWarning, RegistrationInputError
from .ops import get_num_threads
from .prepare import (
    DEFAULT_MAX_POINTS,
    DEFAULT_MAX_SUPERPOINTS,
    CloudPrep,
    PreparedPair,
    as_points,
    check_count,
    check_estimator,
    check_voxel_size,
    count_superpoints,
    median_spacing,
    prepare_pair,
    read_pair,
    to_user,
    typical_extent_voxels,
)
from .pretrained import (
    BUNDLED,
    DEFAULT_WEIGHTS,
    DEMO_FALLBACK_WEIGHTS,
    DEMO_WEIGHTS,
    UNTRAINED,
    WEIGHTS_DIR,
    ModelInfo,
    WeightsNotAvailableError,
    bundled_weights,
    demo_weights_name,
    load_model,
    weights_path,
)
from .registration.confidence import (
    MIN_EST_OVERLAP,
    MIN_INLIERS,
    MIN_SUPPORT_MARGIN,
    SUPPORT_EXCLUSION,
    success_signal,
    support_margin,
)
from .registration.estimate import ESTIMATORS


@dataclass
class RegisterResult:
    """The outcome of :func:`register` (all coordinates in the input's units and frames).

    Attributes:
        transform: ``(4, 4) float64``, source -> reference (``ref ~= src @ R.T + t``).
        src_corr_points, ref_corr_points: ``(K, 3) float64`` correspondences; ``corr_scores (K,)``.
        corr_inliers: ``(K,) bool``, correspondences consistent with ``transform`` (residual
            below the model's acceptance radius).
        src_overlap_points, ref_overlap_points: ``(b, 3)`` / ``(a, 3)`` superpoints and
            ``src_overlap (b,)``, ``ref_overlap (a,)``: the network's predicted overlap in [0, 1].
        num_inliers, inlier_ratio: inlier count and fraction of the K correspondences.
        estimated_overlap: fraction of the source points that land within ``overlap_radius`` of the
            reference after ``transform``; ``estimated_overlap_ref`` the other way round.
        predicted_overlap_src / _ref: fraction of superpoints predicted overlapping (> theta_o).
        num_competing_inliers, support_margin: the inliers of the best competing pose, estimated
            by FSR from the correspondences farther than 2x the inlier radius from ``transform``,
            and ``num_inliers / max(1, num_competing_inliers)``
            (:func:`oaaformer.registration.confidence.support_margin`).
        success, confidence, status: the failure signal: success needs >= 20 inliers, a support
            margin >= 2 and an estimated overlap >= 10 %; confidence in [0, 1] is the geometric
            mean of the three, each relative to a comfortable value (50 inliers, margin 3, 30 %);
            status says which check failed. A heuristic, calibrated on synthetic validation pairs
            and the real 3DMatch samples (docs/benchmarks.md, "A success signal"): it flags most
            failures, not all. An estimator that finds no pose (identity), or an untrained model,
            always gives success False.
        estimator_status: the estimator's own status (``ok``, ``fallback``, ``failed``).
        timings: seconds per stage (``model``, ``preprocess``, ``collate``, ``network``, ``pose``,
            ``diagnostics``, ``total``).
        src_points, ref_points: the clouds as the network saw them (after downsampling).
    """

    transform: np.ndarray
    src_corr_points: np.ndarray
    ref_corr_points: np.ndarray
    corr_scores: np.ndarray
    corr_inliers: np.ndarray
    src_overlap_points: np.ndarray
    src_overlap: np.ndarray
    ref_overlap_points: np.ndarray
    ref_overlap: np.ndarray
    num_inliers: int
    inlier_ratio: float
    num_competing_inliers: int
    support_margin: float
    estimated_overlap: float
    estimated_overlap_ref: float
    predicted_overlap_src: float
    predicted_overlap_ref: float
    success: bool
    confidence: float
    status: str
    estimator: str
    estimator_status: str
    weights: str
    trained: bool
    config_name: str
    model_voxel_size: float
    scale: float
    inlier_radius: float
    overlap_radius: float
    device: str
    src_points: np.ndarray
    ref_points: np.ndarray
    preprocessing: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def rotation(self) -> np.ndarray:
        return self.transform[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        return self.transform[:3, 3]

    @property
    def num_correspondences(self) -> int:
        return int(len(self.corr_scores))

    def apply(self, points) -> np.ndarray:
        """Move source points onto the reference: ``(N, 3) float64``."""
        pts = as_points(points, "points")
        return pts @ self.rotation.T + self.translation

    def summary(self) -> str:
        """A few human-readable lines (the CLI prints them)."""
        t = self.timings
        stages = ", ".join(f"{k} {v:.2f}s" for k, v in t.items() if k != "total")
        pre = self.preprocessing
        lines = [
            f"status: {self.status} (confidence {self.confidence:.2f})"
            + ("" if self.trained else "  [UNTRAINED MODEL: random weights, the estimate is meaningless]"),
            f"correspondences: {self.num_correspondences}, inliers {self.num_inliers} "
            f"({self.inlier_ratio:.1%}) within {self.inlier_radius:.4g}; best competing pose "
            f"{self.num_competing_inliers} (support margin {self.support_margin:.2f})",
            f"estimated overlap: {self.estimated_overlap:.1%} of source, {self.estimated_overlap_ref:.1%} "
            f"of reference within {self.overlap_radius:.4g}; predicted overlap (superpoints): "
            f"{self.predicted_overlap_src:.1%} source, {self.predicted_overlap_ref:.1%} reference",
            f"points used: source {pre['src']['num_used']}/{pre['src']['num_input']}, reference "
            f"{pre['ref']['num_used']}/{pre['ref']['num_input']}; model {self.config_name} "
            f"(voxel {self.model_voxel_size:g}), weights {self.weights}, estimator {self.estimator}, "
            f"scale {self.scale:g}, device {self.device}",
            f"time: {t.get('total', float('nan')):.2f}s ({stages})",
        ]
        return "\n".join(lines)

    def to_dict(self, arrays: bool = False) -> dict[str, Any]:
        """JSON-ready dict: the transform and every diagnostic; with ``arrays`` also the
        correspondences and overlap scores."""
        out = {
            "transform": self.transform.tolist(),
            "success": bool(self.success),
            "confidence": float(self.confidence),
            "status": self.status,
            "num_correspondences": self.num_correspondences,
            "num_inliers": int(self.num_inliers),
            "inlier_ratio": float(self.inlier_ratio),
            "num_competing_inliers": int(self.num_competing_inliers),
            "support_margin": float(self.support_margin),
            "estimated_overlap": float(self.estimated_overlap),
            "estimated_overlap_ref": float(self.estimated_overlap_ref),
            "predicted_overlap_src": float(self.predicted_overlap_src),
            "predicted_overlap_ref": float(self.predicted_overlap_ref),
            "inlier_radius": float(self.inlier_radius),
            "overlap_radius": float(self.overlap_radius),
            "estimator": self.estimator,
            "estimator_status": self.estimator_status,
            "weights": self.weights,
            "trained": bool(self.trained),
            "config": self.config_name,
            "model_voxel_size": self.model_voxel_size,
            "scale": self.scale,
            "device": self.device,
            "preprocessing": self.preprocessing,
            "timings": {k: float(v) for k, v in self.timings.items()},
            "warnings": list(self.warnings),
        }
        if arrays:
            for k in (
                "src_corr_points",
                "ref_corr_points",
                "corr_scores",
                "corr_inliers",
                "src_overlap_points",
                "src_overlap",
                "ref_overlap_points",
                "ref_overlap",
            ):
                out[k] = np.asarray(getattr(self, k)).tolist()
        return out

    def __repr__(self) -> str:
        rows = np.array2string(self.transform, precision=4, suppress_small=True, separator=", ")
        return (
            f"RegisterResult(status={self.status!r}, confidence={self.confidence:.2f}, "
            f"inliers={self.num_inliers}/{self.num_correspondences}, "
            f"estimated_overlap={self.estimated_overlap:.2f}, trained={self.trained},\n"
            f"  transform={rows})"
        )


def _np(t) -> np.ndarray:
    return t.detach().cpu().numpy() if isinstance(t, torch.Tensor) else np.asarray(t)


_PER_CORRESPONDENCE = (
    "src_corr_points",
    "ref_corr_points",
    "corr_scores",
    "src_corr_feats",
    "ref_corr_feats",
    "corr_patch",
)


def _support_margin(model, pair: dict[str, Any], src_c: np.ndarray, ref_c: np.ndarray, T_m: np.ndarray, tau: float):
    """The pose's support against the best competing FSR pose (model units)."""

    def solve(keep: np.ndarray):
        idx = torch.as_tensor(np.flatnonzero(keep), device=pair["src_corr_points"].device)
        rest = {k: pair[k][idx] for k in _PER_CORRESPONDENCE if pair.get(k) is not None}
        alt = model.estimate(rest, method="fsr")
        return np.asarray(alt.transform) if alt.success else None

    return support_margin(src_c, ref_c, T_m, solve, tau, SUPPORT_EXCLUSION)


def _finish_pair(
    model, pair: dict[str, Any], p: PreparedPair, estimator: str, timings: dict[str, float]
) -> RegisterResult:
    from scipy.spatial import cKDTree

    cfg, info = model.cfg, model.oaaformer_info
    t0 = time.perf_counter()
    est = model.estimate(pair, method=estimator)  # a registration.RegistrationResult
    T_m = np.asarray(est.transform, dtype=np.float64)
    timings["pose"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if T_m.shape != (4, 4) or not np.isfinite(T_m).all():
        raise RuntimeError(
            f"register: the {estimator} estimator returned a non-finite or mis-shaped transform {T_m.shape}"
        )
    R, t_m = T_m[:3, :3], T_m[:3, 3]
    # back to input units/frames: ref = R src + (t_m / k + c - R c)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t_m / p.scale + p.centre - R @ p.centre
    src_c, ref_c = _np(pair["src_corr_points"]).astype(np.float64), _np(pair["ref_corr_points"]).astype(np.float64)
    scores = _np(pair["corr_scores"]).astype(np.float64)
    tau = float(cfg.pose.acceptance_radius)
    resid = np.linalg.norm(src_c @ R.T + t_m - ref_c, axis=1) if len(src_c) else np.zeros(0)
    inl = resid < tau
    n_inl = int(inl.sum())
    ratio = float(n_inl / len(inl)) if len(inl) else 0.0
    src_m, ref_m = p.src_m.astype(np.float64), p.ref_m.astype(np.float64)
    # one tree per cloud serves the spacing and the overlap in both directions (a rigid motion
    # keeps distances: ref to the moved src is the inversely moved ref to src)
    ref_tree, src_tree = cKDTree(ref_m), cKDTree(src_m)
    # the overlap radius must exceed the sampling spacing, else aligned clouds look disjoint
    r_ov = max(
        float(cfg.data.matching_radius),
        1.5 * median_spacing(ref_m, tree=ref_tree),
        1.5 * median_spacing(src_m, tree=src_tree),
    )
    workers = get_num_threads()
    d_src, _ = ref_tree.query(src_m @ R.T + t_m, k=1, distance_upper_bound=r_ov, workers=workers)
    d_ref, _ = src_tree.query((ref_m - t_m) @ R, k=1, distance_upper_bound=r_ov, workers=workers)
    ov_src, ov_ref = float(np.mean(d_src < r_ov)), float(np.mean(d_ref < r_ov))
    theta_o = float(cfg.overlap.theta_o)
    src_o, ref_o = _np(pair["src_overlap"]).astype(np.float64), _np(pair["ref_overlap"]).astype(np.float64)
    sm = _support_margin(model, pair, src_c, ref_c, T_m, tau)
    success, confidence, status = success_signal(n_inl, sm.margin, ov_src)
    tiny = [
        f"{name} spans {extent * p.scale:.3g} model units"
        for name, extent in (("src", p.prep["src"]["extent"]), ("ref", p.prep["ref"]["extent"]))
        if extent * p.scale <= tau
    ]
    if p.units_notes or tiny:
        # wrong units make every check meaningless (e.g. a cloud within the inlier radius gives
        # "inliers" for any pose): never call such a pair a success
        why = (
            f"{' and '.join(tiny)}, within the inlier radius {tau:g}: any pose looks consistent"
            if tiny
            else "the inputs fail the units check (see the warnings)"
        )
        rest = "" if success else "; " + status.split(": ", 1)[-1]
        success, confidence, status = False, 0.0, f"likely failure: {why}{rest}"
    if not est.success:
        success, confidence = False, 0.0
        status = f"failed: the {estimator} estimator found no pose ({est.message or est.status_name})"
    elif est.status != 0:
        status += f" ({estimator}: {est.status_name}{', ' + est.message if est.message else ''})"
    if not info.trained:  # random weights can look "consistent" by chance: never call it a success
        success = False
        status = f"untrained model (checks: {status})"
    timings["diagnostics"] = time.perf_counter() - t0
    return RegisterResult(
        transform=T,
        src_corr_points=to_user(src_c, p),
        ref_corr_points=to_user(ref_c, p),
        corr_scores=scores,
        corr_inliers=inl,
        src_overlap_points=to_user(_np(pair["src_points_c"]), p),
        src_overlap=src_o,
        ref_overlap_points=to_user(_np(pair["ref_points_c"]), p),
        ref_overlap=ref_o,
        num_inliers=n_inl,
        inlier_ratio=ratio,
        num_competing_inliers=sm.num_competing,
        support_margin=sm.margin,
        estimated_overlap=ov_src,
        estimated_overlap_ref=ov_ref,
        predicted_overlap_src=float(np.mean(src_o > theta_o)) if len(src_o) else 0.0,
        predicted_overlap_ref=float(np.mean(ref_o > theta_o)) if len(ref_o) else 0.0,
        success=success,
        confidence=confidence,
        status=status,
        estimator=estimator,
        estimator_status=est.status_name,
        weights=info.weights,
        trained=info.trained,
        config_name=info.config_name,
        model_voxel_size=info.voxel_size,
        scale=p.scale,
        inlier_radius=tau / p.scale,
        overlap_radius=r_ov / p.scale,
        device=str(next(model.parameters()).device),
        src_points=to_user(p.src_m, p),
        ref_points=to_user(p.ref_m, p),
        preprocessing=p.prep,
        timings=timings,
        warnings=list(p.notes),
    )


def _warn(messages: Iterable[str]) -> None:
    for msg in messages:
        warnings.warn(msg, OAAFormerWarning, stacklevel=3)


def _untrained_note(model) -> list[str]:
    if model.oaaformer_info.trained:
        return []
    return [
        "the model is UNTRAINED (random weights): the transform is meaningless; pass "
        "weights=<checkpoint.pth> for real results"
    ]


def _get_model(model, weights, device):
    t0 = time.perf_counter()
    if model is None:
        model = load_model(weights, device=device)
    elif not hasattr(model, "oaaformer_info"):
        raise TypeError("register: model must come from oaaformer.load_model()")
    if model.training:
        model.eval()  # inference never runs in training mode (GT must not leak into the estimate)
    return model, time.perf_counter() - t0


def register(
    src,
    ref,
    weights=None,
    estimator: str = "fsr",
    voxel_size: float | None = None,
    device=None,
    *,
    model: torch.nn.Module | None = None,
    max_points: int | None = None,
    seed: int = 0,
    max_superpoints: int = DEFAULT_MAX_SUPERPOINTS,
) -> RegisterResult:
    """Estimate the rigid transform that maps ``src`` onto ``ref``.

    Args:
        src, ref: ``(N, 3)`` arrays or tensors (extra columns dropped), Open3D point clouds, or
            file paths (.ply .pcd .xyz .txt .csv .npy .npz .pth KITTI .bin).
        weights: see :func:`load_model` (default: the bundled ``'indoor'`` weights).
        estimator: ``'fsr'`` (default), ``'lgr'``, ``'svd'`` or ``'ransac'``.
        voxel_size: the size in the inputs' units that should correspond to the model's voxel
            (the clouds are rescaled by ``model_voxel / voxel_size``; the returned transform is in
            input units). Default: the inputs are already in the model's units.
        device: ``'cpu'``, ``'cuda'`` or None (CUDA if available).
        model: a model from :func:`load_model` (skips loading; ``weights``/``device`` ignored).
        max_points: per-cloud cap after grid subsampling, an int >= 3 (default
            ``cfg.data.point_limit`` or 30000).
        seed: an int >= 0 that seeds the random cap (results are reproducible).
        max_superpoints: refuse (:class:`RegistrationInputError`, before the network runs) a
            cloud with more superpoints than this at the coarsest level (default 2048; the
            training clouds have a few hundred, and the coarse stage grows quadratically).

    Returns:
        :class:`RegisterResult`. Input problems the API fixed or suspects are also issued as
        :class:`OAAFormerWarning`.

    Raises:
        RegistrationInputError: identical clouds, too few points, more superpoints than
            ``max_superpoints``, bad estimator/voxel_size/device/max_points/seed.
        PointCloudError / PointCloudFileError / FileNotFoundError: unreadable or invalid input.
        WeightsNotAvailableError, CheckpointError: the weights cannot be used.
    """
    return register_many(
        [(src, ref)],
        batch_size=1,
        weights=weights,
        estimator=estimator,
        voxel_size=voxel_size,
        device=device,
        model=model,
        max_points=max_points,
        seed=seed,
        max_superpoints=max_superpoints,
        _single=True,
    )[0]


def register_many(
    pairs: Sequence,
    batch_size: int = 4,
    weights=None,
    estimator: str = "fsr",
    voxel_size: float | None = None,
    device=None,
    *,
    model: torch.nn.Module | None = None,
    max_points: int | None = None,
    seed: int = 0,
    max_superpoints: int = DEFAULT_MAX_SUPERPOINTS,
    _single: bool = False,
) -> list[RegisterResult]:
    """Register many pairs, ``batch_size`` pairs per network call.

    Args:
        pairs: sequence of ``(src, ref)`` tuples or ``{"src": ..., "ref": ...}`` dicts (each cloud
            any input :func:`register` accepts).
        batch_size: pairs stacked into one forward pass (B > 1 shares the backbone call; per-pair
            results equal those of :func:`register`).
        Other arguments as in :func:`register`.

    Returns:
        One :class:`RegisterResult` per pair, in order. ``timings["network"]`` is the batch's network
        time divided by its size (``network_batch`` the whole call).
    """
    from .data import collate

    estimator = check_estimator(estimator)
    if estimator == "ransac":  # before the model loads
        from .errors import require_extra

        require_extra("open3d", "register(estimator='ransac')")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise RegistrationInputError(f"register_many: batch_size must be an int >= 1, got {batch_size!r}")
    check_voxel_size(voxel_size)
    max_points = check_count(max_points, "max_points", 3)
    seed = check_count(seed, "seed", 0, default=0)
    max_superpoints = check_count(max_superpoints, "max_superpoints", 1, default=DEFAULT_MAX_SUPERPOINTS)
    t_start = time.perf_counter()
    pairs = list(pairs)
    if not pairs:
        return []
    clouds = []
    t_prep: list[float] = []
    for i, item in enumerate(pairs):  # inputs first: a bad file is reported before a model loads
        if isinstance(item, dict):
            if "src" not in item or "ref" not in item:
                raise TypeError(f"register_many: pairs[{i}] dict needs keys 'src' and 'ref', got {sorted(item)}")
            s, r = item["src"], item["ref"]
        elif isinstance(item, (tuple, list)) and len(item) == 2:
            s, r = item
        else:
            raise TypeError(f"register_many: pairs[{i}] must be a (src, ref) pair or a dict, got {type(item).__name__}")
        t0 = time.perf_counter()
        clouds.append(read_pair(s, r, "" if _single else f"[{i}]"))
        t_prep.append(time.perf_counter() - t0)
    model, t_model = _get_model(model, weights, device)
    cfg = model.cfg
    if max_points is None:
        max_points = max(int(cfg.data.point_limit or DEFAULT_MAX_POINTS), 3)
    prepared: list[PreparedPair] = []
    for i, (s, r) in enumerate(clouds):
        t0 = time.perf_counter()
        prepared.append(
            prepare_pair(s, r, cfg, voxel_size, max_points, seed, "" if _single else f"[{i}]", max_superpoints)
        )
        t_prep[i] += time.perf_counter() - t0
        _warn(prepared[-1].notes)
    _warn(_untrained_note(model))
    results: list[RegisterResult] = []
    for start in range(0, len(prepared), batch_size):
        chunk = prepared[start : start + batch_size]
        t0 = time.perf_counter()
        batch = collate([{"src_points": p.src_m, "ref_points": p.ref_m} for p in chunk], cfg, full_upsampling=False)
        t_collate = time.perf_counter() - t0
        t0 = time.perf_counter()
        with torch.inference_mode():
            out = model(batch, compute_gt=False, estimate=False)
        t_net = time.perf_counter() - t0
        outs = [out] if len(chunk) == 1 else out["pairs"]
        for j, (p, pair) in enumerate(zip(chunk, outs)):
            timings = {
                "model": t_model if start + j == 0 else 0.0,
                "preprocess": t_prep[start + j],
                "collate": t_collate / len(chunk),
                "network": t_net / len(chunk),
            }
            if len(chunk) > 1:
                timings["network_batch"] = t_net
            with torch.inference_mode():
                res = _finish_pair(model, pair, p, estimator, timings)
            res.warnings.extend(_untrained_note(model))
            res.timings["total"] = (
                (time.perf_counter() - t_start)
                if _single
                else sum(v for k, v in res.timings.items() if k != "network_batch")
            )
            results.append(res)
    return results


__all__ = [
    "register",
    "register_many",
    "RegisterResult",
    # re-exported from oaaformer.pretrained, .prepare, .errors, .demo and .registration
    "load_model",
    "ModelInfo",
    "bundled_weights",
    "weights_path",
    "demo_weights_name",
    "WEIGHTS_DIR",
    "BUNDLED",
    "DEFAULT_WEIGHTS",
    "DEMO_WEIGHTS",
    "DEMO_FALLBACK_WEIGHTS",
    "UNTRAINED",
    "WeightsNotAvailableError",
    "OAAFormerWarning",
    "RegistrationInputError",
    "as_points",
    "median_spacing",
    "count_superpoints",
    "typical_extent_voxels",
    "CloudPrep",
    "DEFAULT_MAX_POINTS",
    "DEFAULT_MAX_SUPERPOINTS",
    "run_demo",
    "demo_pair",
    "success_signal",
    "MIN_INLIERS",
    "MIN_SUPPORT_MARGIN",
    "SUPPORT_EXCLUSION",
    "MIN_EST_OVERLAP",
    "ESTIMATORS",
]

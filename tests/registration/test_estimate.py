"""estimate_transform: every method through PoseConfig, model-style torch inputs, and the
FSRConfig <-> fsr keyword contract."""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest
import torch

from oaaformer.config.schema import FSRConfig, PoseConfig
from oaaformer.registration import RegistrationResult, estimate_transform, fsr

from ._cases import rmse, synthetic
from ._reference import weighted_svd_ref


def test_fsr_config_fields_are_fsr_keywords():
    params = inspect.signature(fsr).parameters
    for f in dataclasses.fields(FSRConfig):
        assert f.name in params, f.name
        assert params[f.name].kind is inspect.Parameter.KEYWORD_ONLY
        assert getattr(FSRConfig(), f.name) == params[f.name].default, f.name


@pytest.mark.parametrize("method", ["fsr", "lgr", "svd", pytest.param("ransac", marks=pytest.mark.open3d)])
def test_every_method(rng, method):
    src, ref, z, fs, fr, T, inl = synthetic(rng, 600, 0.6, noise=0.005)
    patch = np.arange(600) // 10  # inliers come first: the first 36 patches are clean
    cfg = PoseConfig(ransac_iterations=5000, ransac_confidence=0.999, svd_top_n=600)
    if method == "svd":  # the weighted SVD needs (nearly) clean input
        src, ref, z, inl = src[:360], ref[:360], z[:360], inl[:360]
        fs, fr, patch = fs[:360], fr[:360], patch[:360]
    res = estimate_transform(method, src, ref, z, fs, fr, patch, cfg)
    assert isinstance(res, RegistrationResult) and res.method == method and res.success
    assert rmse(res.transform, T, src) < 0.02
    assert res.transformation.shape == (4, 4) and res.inlier_mask[inl].mean() > 0.95


def test_model_style_torch_inputs(rng):
    """The model passes float32 tensors (possibly requiring grad) and reads .transformation."""
    src, ref, z, fs, fr, T, _ = synthetic(rng, 500, 0.3, noise=0.005)
    t = lambda a: torch.tensor(a, dtype=torch.float32, requires_grad=a.ndim == 2)  # noqa: E731
    patch = torch.arange(500) // 10
    for method in ("fsr", "lgr"):
        res = estimate_transform(method, t(src), t(ref), t(z), t(fs), t(fr), patch, PoseConfig())
        out = torch.as_tensor(res.transformation, dtype=torch.float32)
        assert rmse(out.double().numpy(), T, src) < 0.02


def test_unknown_method_and_missing_patch(rng):
    src, ref, z, *_ = synthetic(rng, 50, 0.5)
    with pytest.raises(ValueError, match="method must be one of"):
        estimate_transform("icp", src, ref, z)
    with pytest.raises(ValueError, match="needs corr_patch"):
        estimate_transform("lgr", src, ref, z)


def test_lgr_radius_overrides_the_shared_one(rng):
    """``lgr_acceptance_radius`` (tau_lgr) replaces ``acceptance_radius`` for LGR only: LGR with
    (shared 0.3, lgr 0.02) equals LGR with shared 0.02, and FSR is untouched by it."""
    src, ref, z, fs, fr, T, _ = synthetic(rng, 400, 0.4, noise=0.01)
    patch = np.arange(400) // 8
    split = PoseConfig(acceptance_radius=0.3, lgr_acceptance_radius=0.02)
    lgr_split = estimate_transform("lgr", src, ref, z, fs, fr, patch, split)
    lgr_tight = estimate_transform("lgr", src, ref, z, fs, fr, patch, PoseConfig(acceptance_radius=0.02))
    lgr_loose = estimate_transform("lgr", src, ref, z, fs, fr, patch, PoseConfig(acceptance_radius=0.3))
    np.testing.assert_array_equal(lgr_split.transform, lgr_tight.transform)
    np.testing.assert_array_equal(lgr_split.inlier_mask, lgr_tight.inlier_mask)
    assert lgr_loose.inlier_mask.sum() > lgr_tight.inlier_mask.sum()  # the radius really differs
    fsr_split = estimate_transform("fsr", src, ref, z, fs, fr, patch, split)
    fsr_shared = estimate_transform("fsr", src, ref, z, fs, fr, patch, PoseConfig(acceptance_radius=0.3))
    np.testing.assert_array_equal(fsr_split.transform, fsr_shared.transform)


def test_ransac_settings_reach_open3d_wrapper(monkeypatch):
    import sys

    ransac_module = sys.modules["oaaformer.registration.ransac"]  # the package re-exports the function
    seen = {}

    def spy(src, ref, thr, iters, conf, seed=None, **kw):
        seen.update(thr=thr, iters=iters, conf=conf, **kw)
        return RegistrationResult(np.eye(4), 0, np.zeros(len(src), bool), iters, len(src), False, 2, 0.0, "ransac")

    monkeypatch.setattr(ransac_module, "ransac", spy)
    p = np.zeros((5, 3))
    cfg = PoseConfig(
        ransac_distance=0.07, ransac_iterations=1234, ransac_confidence=0.9, ransac_n=4, ransac_checkers=True
    )
    estimate_transform("ransac", p, p, cfg_pose=cfg)
    assert seen == {"thr": 0.07, "iters": 1234, "conf": 0.9, "ransac_n": 4, "checkers": True}
    estimate_transform("ransac", p, p, cfg_pose=PoseConfig())
    assert seen["checkers"] is False and seen["iters"] == 50000  # the paper's protocol by default


def test_lgr_solves_in_float64_on_float32_model_outputs(rng):
    """The SVDs run in float64 even when the correspondences come as float32.
    KITTI-scale coordinates (~100 m) where a float32 solve is off by ~1e-5; reference: the float64
    weighted SVD of the same (float32-rounded) points, every correspondence an inlier."""
    from scipy.spatial.transform import Rotation

    n = 400
    src = (rng.uniform(-30, 30, (n, 3)) + [100.0, -80.0, 5.0]).astype(np.float32)
    R = Rotation.from_euler("zyx", [25, 4, -3], degrees=True).as_matrix()
    ref = (src.astype(np.float64) @ R.T + [1.5, -0.7, 0.2] + rng.normal(0, 0.01, (n, 3))).astype(np.float32)
    patch = np.arange(n) // 8
    t32 = estimate_transform(
        "lgr",
        torch.from_numpy(src),
        torch.from_numpy(ref),
        torch.ones(n),
        None,
        None,
        torch.from_numpy(patch),
        PoseConfig(acceptance_radius=0.1),
    )
    t64 = estimate_transform(
        "lgr",
        src.astype(np.float64),
        ref.astype(np.float64),
        np.ones(n),
        None,
        None,
        patch,
        PoseConfig(acceptance_radius=0.1),
    )
    np.testing.assert_array_equal(t32.transform, t64.transform)
    T_ref, ok = weighted_svd_ref(src, ref)
    assert ok and t32.inlier_mask.all()
    np.testing.assert_allclose(t32.transform[:3, :3], T_ref[:3, :3], atol=1e-9)
    np.testing.assert_allclose(t32.transform[:3, 3], T_ref[:3, 3], atol=1e-7)

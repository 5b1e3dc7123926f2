"""FSR (C++) against the numpy reference of paper Section 3.4, exact recovery, the real fragment,
thread invariance, batched hypotheses == single weighted SVDs, and the bad-input list."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from oaaformer.registration import RegistrationResult, fsr, weighted_svd

from ._cases import fragment_correspondences, load_pair, rmse, synthetic
from ._reference import fsr_ref


def _close(T, T_gt, atol):
    return np.abs(T - T_gt).max() <= atol


@pytest.mark.parametrize("use_scores", [True, False])
@pytest.mark.parametrize("use_feats", [True, False])
def test_exact_recovery_90_percent_outliers(rng, use_scores, use_feats):
    src, ref, z, fs, fr, T, inl = synthetic(rng, 1000, 0.1)
    res = fsr(src, ref, z if use_scores else None, fs if use_feats else None, fr if use_feats else None)
    assert isinstance(res, RegistrationResult) and res.success and res.status == 0
    assert _close(res.transform, T, 1e-6), np.abs(res.transform - T).max()
    assert res.inlier_mask.shape == (1000,) and res.inlier_mask[inl].all()
    assert res.num_inliers == int(res.inlier_mask.sum()) and 100 <= res.num_inliers < 110
    assert 1 <= res.num_hypotheses <= math.ceil(0.3 * 1000)
    assert res.inlier_ratio == pytest.approx(res.num_inliers / 1000)


@pytest.mark.parametrize("with_feats", [True, False])
def test_matches_numpy_reference(rng, with_feats):
    src, ref, z, fs, fr, T, _ = synthetic(rng, 160, 0.25, noise=0.01)
    fs, fr = (fs, fr) if with_feats else (None, None)
    res = fsr(src, ref, z, fs, fr, return_hypotheses=True)
    want = fsr_ref(src, ref, z, fs, fr)
    d = res.details
    assert list(d["seed_idx"]) == want["seeds"]
    np.testing.assert_allclose(d["spectral"], want["spectral"], rtol=1e-9, atol=1e-12)
    assert [list(c) for c in d["consensus"]] == want["sets"]
    np.testing.assert_allclose(d["consensus_weights"], np.stack(want["weights"]), atol=1e-9)
    assert list(d["hyp_inliers"]) == want["counts"]
    assert d["best_seed"] == want["best"]
    np.testing.assert_allclose(res.transform, want["transform"], atol=1e-9)
    assert rmse(res.transform, T, src) < 0.01


def test_hypotheses_equal_single_weighted_svd(rng):
    """The batched per-seed solver gives exactly what a single weighted SVD of each consensus
    set with its weights gives."""
    src, ref, z, fs, fr, _, _ = synthetic(rng, 700, 0.2, noise=0.01)
    d = fsr(src, ref, z, fs, fr, return_hypotheses=True).details
    for h, cs, w, ok in zip(d["hypotheses"], d["consensus"], d["consensus_weights"], d["hypothesis_ok"]):
        T, ok1 = weighted_svd(src[cs], ref[cs], w, return_ok=True)
        assert np.array_equal(T, h) and ok1 == ok
    assert (d["consensus"][:, 0] == d["seed_idx"]).all()


@pytest.mark.parametrize(
    "kw", [dict(), dict(knn_space="xyz"), dict(knn_space="score"), dict(spectral_max=0), dict(scores=None)]
)
def test_identical_for_1_and_2_threads(rng, kw):
    src, ref, z, fs, fr, _, _ = synthetic(rng, 3000, 0.1, noise=0.01)
    z = kw.pop("scores", z)
    a = fsr(src, ref, z, fs, fr, num_threads=1, **kw)
    b = fsr(src, ref, z, fs, fr, num_threads=2, **kw)
    assert np.array_equal(a.transform, b.transform)
    assert np.array_equal(a.inlier_mask, b.inlier_mask)
    for key in ("seed_idx", "hyp_inliers", "spectral", "confidence"):
        assert np.array_equal(a.details[key], b.details[key]), key
    assert a.success


@pytest.mark.parametrize(
    "kw",
    [
        dict(knn_space="xyz"),
        dict(knn_space="score"),
        dict(seed_score="eig"),
        dict(seed_score="conf"),
        dict(cm_length=False),
        dict(refine_steps=0),
        dict(nms_radius=0.0),
        dict(spectral_max=200),
        dict(cm_zero_diag=True),
        dict(k=40),
    ],
)
def test_options_still_recover(rng, kw):
    src, ref, z, fs, fr, T, _ = synthetic(rng, 800, 0.3)
    res = fsr(src, ref, z, fs, fr, **kw)
    assert res.success and rmse(res.transform, T, src) < 1e-5
    if kw.get("refine_steps") == 0:
        assert res.details["refine_iterations"] == 0


def test_k_larger_than_n_uses_n(rng):
    src, ref, z, fs, fr, T, _ = synthetic(rng, 40, 0.5)
    res = fsr(src, ref, z, fs, fr, k=10**6)
    assert res.details["k_used"] == 40 and res.success and rmse(res.transform, T, src) < 1e-5


def test_max_corr_and_torch_input(rng):
    src, ref, z, fs, fr, T, inl = synthetic(rng, 6000, 0.1)
    res = fsr(torch.from_numpy(src), torch.from_numpy(ref), torch.from_numpy(z))
    assert res.details["num_used"] == 5000 and res.inlier_mask.shape == (6000,)
    assert np.isin(res.details["used_idx"], np.argsort(-z, kind="stable")[:5000]).all()
    # not exact: a few random outliers fall within tau_a and enter the refinement
    assert rmse(res.transform, T, src) < 1e-3 and res.inlier_mask[inl].all()
    small = fsr(src, ref, z, max_corr=300)
    assert small.details["num_used"] == 300 and small.inlier_mask.shape == (6000,)


@pytest.mark.parametrize("ratio", [0.05, 0.1, 0.3])
def test_real_fragment_with_synthetic_outliers(shared_data, ratio):
    rng = np.random.default_rng(int(ratio * 100))
    src_pts, ref_pts, T = load_pair(shared_data)
    src, ref, inl = fragment_correspondences(rng, src_pts, ref_pts, T, 2500, ratio)
    noisy = np.where(inl, rng.beta(3, 2, len(inl)), rng.beta(2, 3, len(inl)))
    for scores in (noisy, None):
        res = fsr(src, ref, scores)
        assert res.success and rmse(res.transform, T, src_pts) < 0.05, (ratio, scores is None)
        # true inliers (1 cm noise) lie within tau_a = 0.1 of the estimate
        assert res.inlier_mask[inl].mean() > 0.98


# ---- bad input: clear errors naming the argument, or a documented failed result ----------


def _pts(n=20, seed=0):
    return np.random.default_rng(seed).uniform(0, 1, (n, 3))


@pytest.mark.parametrize("n", [0, 1, 2])
def test_fewer_than_3_correspondences_fail_cleanly(n):
    res = fsr(_pts(n), _pts(n, 1))
    assert not res.success and res.status == 2 and np.array_equal(res.transform, np.eye(4))
    assert res.inlier_mask.shape == (n,) and res.num_inliers == 0 and "fewer than 3" in res.message


@pytest.mark.parametrize("case", ["collinear", "coincident", "zero_scores"])
def test_degenerate_inputs_fail_cleanly(case):
    src = _pts(50)
    ref = src + 0.5
    scores = None
    if case == "collinear":
        src = np.outer(np.linspace(0, 2, 50), [1.0, 0.5, -0.2])
        ref = src + 1.0
    elif case == "coincident":
        src = np.ones((50, 3))
        ref = np.full((50, 3), 2.0)
    else:
        scores = np.zeros(50)
    res = fsr(src, ref, scores)
    assert not res.success and res.status == 2 and np.array_equal(res.transform, np.eye(4))
    assert res.message


BAD = [
    (dict(src_corr=[[0, 0, 0]] * 5), TypeError, "fsr: src_corr must be a numpy array"),
    (dict(src_corr=np.zeros((5, 3), np.int32)), TypeError, "fsr: src_corr must be float32"),
    (dict(src_corr=np.zeros((5, 2))), ValueError, "fsr: src_corr must be"),
    (dict(ref_corr=np.zeros((4, 3))), ValueError, "fsr: ref_corr must be"),
    (dict(scores=np.ones(4)), ValueError, "fsr: scores must be"),
    (dict(scores=-np.ones(5)), ValueError, "scores must be >= 0"),
    (dict(scores=np.array([1, 1, np.nan, 1, 1.0])), ValueError, "scores must have finite"),
    (dict(src_corr=np.array([[0, 0, np.inf]] * 5)), ValueError, "src_corr must have finite"),
    (dict(ref_corr=np.array([[np.nan, 0, 0]] * 5)), ValueError, "ref_corr must have finite"),
    (dict(src_feats=np.ones((5, 4), np.float32)), ValueError, "src_feats and ref_feats"),
    (dict(src_feats=np.ones((4, 4)), ref_feats=np.ones((4, 4))), ValueError, "fsr: src_feats"),
    (dict(src_feats=np.ones((5, 4)), ref_feats=np.ones((5, 3))), ValueError, "fsr: ref_feats"),
    (dict(src_feats=np.full((5, 4), np.nan), ref_feats=np.ones((5, 4))), ValueError, "src_feats must have finite"),
    (dict(k=2), ValueError, "fsr: k must be >= 3"),
    (dict(k=3.5), TypeError, "fsr: k must be an int"),
    (dict(acceptance_radius=0.0), ValueError, "fsr: acceptance_radius"),
    (dict(acceptance_radius=np.nan), ValueError, "fsr: acceptance_radius"),
    (dict(seed_ratio=1.5), ValueError, "seed_ratio must be in"),
    (dict(seed_ratio=0.0), ValueError, "fsr: seed_ratio"),
    (dict(nms_radius=-1.0), ValueError, "fsr: nms_radius"),
    (dict(seed_score="bogus"), ValueError, "fsr: seed_score must be one of"),
    (dict(knn_space="sc2"), ValueError, "second-order variant is not part"),
    (dict(refine_steps=-1), ValueError, "fsr: refine_steps"),
]


@pytest.mark.parametrize("kw,exc,msg", BAD)
def test_bad_input_raises_naming_the_argument(kw, exc, msg):
    args = dict(src_corr=_pts(5), ref_corr=_pts(5, 1), scores=None)
    args.update({k: v for k, v in kw.items() if k in ("src_corr", "ref_corr", "scores", "src_feats", "ref_feats")})
    opts = {k: v for k, v in kw.items() if k not in args}
    with pytest.raises(exc, match=msg):
        fsr(**args, **opts)


def test_binding_validates_what_crosses_it():
    from oaaformer import _ext

    p = np.zeros((5, 3))
    with pytest.raises(ValueError, match="fsr: src_corr must be \\(N, 3\\)"):
        _ext.fsr_register(np.zeros((5, 2)), p)
    with pytest.raises(ValueError, match="fsr: ref_corr"):
        _ext.fsr_register(p, np.zeros((6, 3)))
    with pytest.raises(ValueError, match="fsr: scores"):
        _ext.fsr_register(p, p, np.ones(3))
    with pytest.raises(ValueError, match="src_corr must have finite"):
        _ext.fsr_register(np.full((5, 3), np.nan), p)
    with pytest.raises(ValueError, match="k must be >= 3"):
        _ext.fsr_register(p, p, k=1)
    with pytest.raises(ValueError, match="knn_space"):
        _ext.fsr_register(p, p, knn_space="nope")
    with pytest.raises(ValueError, match="weighted_svd: src"):
        _ext.weighted_svd(np.zeros((2, 5, 2)), np.zeros((2, 5, 2)))


def test_result_is_frozen_and_readable(rng):
    src, ref, z, _, _, T, _ = synthetic(rng, 300, 0.3)
    res = fsr(src, ref, z)
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.num_inliers = 3
    with pytest.raises(ValueError):
        res.transform[0, 0] = 2.0  # read-only array
    assert np.array_equal(res.rotation, res.transform[:3, :3])
    assert np.array_equal(res.translation, res.transform[:3, 3])
    assert np.array_equal(res.transformation, res.transform)
    assert res.transformation.flags.writeable
    text = repr(res)
    assert "method='fsr'" in text and "success=True" in text and "inliers=" in text
    assert res.time_s > 0

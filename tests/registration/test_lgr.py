"""LGR (torch) on a synthetic patch-structured case, against the numpy loop reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from oaaformer.registration import lgr

from ._cases import apply, random_transform, rmse
from ._reference import lgr_ref


def _patches(rng, num_patches=40, per_patch=12, good=6, noise=0.005):
    """Coarse matches: the first `good` patches hold true correspondences (+ noise), the others
    a consistent but wrong local motion each; scores favour nothing."""
    T = random_transform(rng)
    src, ref, patch = [], [], []
    for pid in range(num_patches):
        centre = rng.uniform(0, 3, 3)
        p = centre + rng.normal(0, 0.1, (per_patch, 3))
        if pid < good:
            q = apply(T, p) + rng.normal(0, noise, p.shape)
        else:
            q = apply(random_transform(rng), p)  # locally rigid, globally wrong
        src.append(p), ref.append(q), patch.append(np.full(per_patch, pid))
    src, ref, patch = np.concatenate(src), np.concatenate(ref), np.concatenate(patch)
    perm = rng.permutation(len(src))  # correspondences need not be grouped by patch
    return src[perm], ref[perm], rng.uniform(0.2, 1.0, len(src)), patch[perm], T


def test_patch_structured_recovery_matches_reference(rng):
    src, ref, scores, patch, T = _patches(rng)
    out = lgr(torch.tensor(ref), torch.tensor(src), torch.tensor(scores), torch.tensor(patch))
    assert out.shape == (4, 4) and out.dtype == torch.float64
    want = lgr_ref(ref, src, scores, patch)
    np.testing.assert_allclose(out.numpy(), want, atol=1e-9)
    assert rmse(out.numpy(), T, src) < 0.01
    # float32 inputs keep float32 and agree
    out32 = lgr(torch.tensor(ref).float(), torch.tensor(src).float(), torch.tensor(scores).float(), torch.tensor(patch))
    assert out32.dtype == torch.float32
    np.testing.assert_allclose(out32.double().numpy(), want, atol=1e-4)


def test_no_patch_with_enough_correspondences_uses_global_svd(rng):
    T = random_transform(rng)
    src = rng.uniform(0, 3, (30, 3))
    ref = apply(T, src)
    patch = np.arange(30)  # one correspondence per coarse match
    scores = rng.uniform(0.5, 1.0, 30)
    out = lgr(torch.tensor(ref), torch.tensor(src), torch.tensor(scores), torch.tensor(patch))
    np.testing.assert_allclose(out.numpy(), lgr_ref(ref, src, scores, patch), atol=1e-9)
    assert rmse(out.numpy(), T, src) < 1e-6


def test_refine_steps_zero_returns_the_best_local_hypothesis(rng):
    src, ref, scores, patch, T = _patches(rng, good=10)
    out0 = lgr(torch.tensor(ref), torch.tensor(src), torch.tensor(scores), torch.tensor(patch), refine_steps=0)
    np.testing.assert_allclose(out0.numpy(), lgr_ref(ref, src, scores, patch, refine_steps=0), atol=1e-9)


def test_bad_and_degenerate_input():
    z = torch.zeros(2, 3, dtype=torch.float64)
    eye = lgr(z, z, torch.ones(2), torch.zeros(2, dtype=torch.int64))
    assert torch.equal(eye, torch.eye(4, dtype=torch.float64))  # fewer than 3
    line = torch.tensor(np.outer(np.arange(10.0), [1, 2, 3]))
    eye = lgr(line, line, torch.ones(10), torch.zeros(10, dtype=torch.int64))
    assert torch.equal(eye, torch.eye(4, dtype=torch.float64))  # collinear
    p = torch.rand(10, 3)
    with pytest.raises(TypeError, match="lgr: corr_patch"):
        lgr(p, p, torch.ones(10), np.zeros(10))
    with pytest.raises(ValueError, match="lgr: corr_scores and corr_patch"):
        lgr(p, p, torch.ones(9), torch.zeros(10, dtype=torch.int64))
    with pytest.raises(ValueError, match="lgr: src_corr_points"):
        lgr(p, torch.rand(9, 3), torch.ones(10), torch.zeros(10, dtype=torch.int64))
    bad = p.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        lgr(bad, p, torch.ones(10), torch.zeros(10, dtype=torch.int64))

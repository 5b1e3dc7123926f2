"""weighted_svd (C++ float64) and weighted_svd_torch against the numpy float64 reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from oaaformer.registration import weighted_svd, weighted_svd_torch

from ._cases import apply, random_transform
from ._reference import weighted_svd_ref


def _problem(rng, n, noise=0.02):
    T = random_transform(rng)
    src = rng.uniform(-1, 1, (n, 3))
    ref = apply(T, src) + rng.normal(0, noise, (n, 3))
    return src, ref, rng.uniform(0.05, 1.0, n), T


def test_matches_reference_and_recovers(rng):
    for n in (3, 4, 10, 200):
        src, ref, w, _ = _problem(rng, n)
        for weights in (w, None):
            T = weighted_svd(src, ref, weights)
            T_ref, ok = weighted_svd_ref(src, ref, weights)
            assert ok and T.shape == (4, 4) and T.dtype == np.float64
            np.testing.assert_allclose(T, T_ref, atol=1e-10)
    src, ref, w, T_gt = _problem(rng, 50, noise=0.0)
    np.testing.assert_allclose(weighted_svd(src, ref, w, eps=0.0), T_gt, atol=1e-12)
    # rotation, not reflection
    R = weighted_svd(src, ref * np.array([-1.0, 1.0, 1.0]))[:3, :3]
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


def test_batched_equals_single_and_threads(rng):
    B, n = 7, 25
    probs = [_problem(rng, n) for _ in range(B)]
    src = np.stack([p[0] for p in probs])
    ref = np.stack([p[1] for p in probs])
    w = np.stack([p[2] for p in probs])
    w[3] = 0.0  # a degenerate item inside the batch
    T1, ok1 = weighted_svd(src, ref, w, return_ok=True, num_threads=1)
    T2, ok2 = weighted_svd(src, ref, w, return_ok=True, num_threads=2)
    assert T1.shape == (B, 4, 4) and ok1.dtype == np.bool_
    assert np.array_equal(T1, T2) and np.array_equal(ok1, ok2)
    for b in range(B):
        Tb, okb = weighted_svd(src[b], ref[b], w[b], return_ok=True)
        assert np.array_equal(Tb, T1[b]) and okb == ok1[b]
    assert not ok1[3] and np.array_equal(T1[3], np.eye(4))


def test_torch_in_torch_out_and_layouts(rng):
    src, ref, w, _ = _problem(rng, 30)
    T_np = weighted_svd(src, ref, w)
    T_t = weighted_svd(torch.from_numpy(src).float(), torch.from_numpy(ref).float(), torch.from_numpy(w))
    assert isinstance(T_t, torch.Tensor) and T_t.dtype == torch.float64
    np.testing.assert_allclose(T_t.numpy(), T_np, atol=1e-5)  # float32 inputs
    # non-contiguous input gives the same answer
    src_f = np.asfortranarray(src)
    assert np.array_equal(weighted_svd(src_f, ref, w), T_np)


@pytest.mark.parametrize("case", ["n<3", "two_weights", "zero_weights", "collinear", "coincident"])
def test_degenerate_identity(rng, case):
    src, ref, w, _ = _problem(rng, 10)
    if case == "n<3":
        src, ref, w = src[:2], ref[:2], w[:2]
    elif case == "two_weights":
        w[2:] = 0.0
    elif case == "zero_weights":
        w[:] = -1.0  # negatives count as 0
    elif case == "collinear":
        src = np.outer(np.arange(10.0), [1.0, -2.0, 0.5])
    else:
        src = np.ones((10, 3))
    T, ok = weighted_svd(src, ref, w, return_ok=True)
    assert not ok and np.array_equal(T, np.eye(4))
    assert weighted_svd_ref(src, ref, w)[1] is False


def test_bad_input():
    good = np.zeros((5, 3))
    with pytest.raises(TypeError, match="weighted_svd: src"):
        weighted_svd([[0, 0, 0]] * 5, good)
    with pytest.raises(TypeError, match="weighted_svd: src"):
        weighted_svd(np.zeros((5, 3), np.int64), good)
    with pytest.raises(ValueError, match="weighted_svd: src"):
        weighted_svd(np.zeros((5, 2)), good)
    with pytest.raises(ValueError, match="weighted_svd: ref"):
        weighted_svd(good, np.zeros((4, 3)))
    with pytest.raises(ValueError, match="weighted_svd: weights"):
        weighted_svd(good, good, np.ones(4))
    bad = good.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="src must have finite values"):
        weighted_svd(bad, good)
    with pytest.raises(ValueError, match="weights must have finite values"):
        weighted_svd(good, good, np.array([1, 1, np.inf, 1, 1.0]))


def test_torch_version_matches_reference_batched(rng):
    B, n = 5, 40
    probs = [_problem(rng, n) for _ in range(B)]
    src = torch.tensor(np.stack([p[0] for p in probs]))
    ref = torch.tensor(np.stack([p[1] for p in probs]))
    w = torch.tensor(np.stack([p[2] for p in probs]))
    w[2, 3:] = 0.0  # only 3 non-zero weights: still valid
    w[4] = 0.0  # degenerate
    T, ok = weighted_svd_torch(src, ref, w, return_ok=True)
    assert T.shape == (B, 4, 4) and T.dtype == torch.float64
    for b in range(B):
        T_ref, ok_ref = weighted_svd_ref(src[b].numpy(), ref[b].numpy(), w[b].numpy())
        assert bool(ok[b]) == ok_ref
        np.testing.assert_allclose(T[b].numpy(), T_ref, atol=1e-10)
    # unbatched call, float32, default weights
    T1 = weighted_svd_torch(src[0].float(), ref[0].float())
    np.testing.assert_allclose(T1.numpy(), weighted_svd_ref(src[0].numpy(), ref[0].numpy())[0], atol=2e-5)


def test_torch_gradcheck_and_degenerate_grad(rng):
    src, ref, w, _ = _problem(rng, 8, noise=0.1)
    s = torch.tensor(src[None], requires_grad=True)
    r = torch.tensor(ref[None], requires_grad=True)
    ww = torch.tensor(w[None], requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b, c: weighted_svd_torch(a, b, c), (s, r, ww), eps=1e-6, atol=1e-6)
    # a degenerate item (collinear) gives identity and finite (zero) gradients
    line = torch.tensor(np.outer(np.arange(8.0), [1.0, 2.0, 3.0])[None], requires_grad=True)
    T = weighted_svd_torch(line, r)
    T.sum().backward()
    assert torch.equal(T[0], torch.eye(4, dtype=torch.float64))
    assert torch.isfinite(line.grad).all() and (line.grad == 0).all()


@pytest.mark.gpu
def test_torch_version_on_cuda(rng):
    src, ref, w, _ = _problem(rng, 30)
    dev = torch.device("cuda")
    T = weighted_svd_torch(
        torch.tensor(src, device=dev)[None], torch.tensor(ref, device=dev)[None], torch.tensor(w, device=dev)[None]
    )
    assert T.device.type == "cuda"
    np.testing.assert_allclose(T[0].cpu().numpy(), weighted_svd_ref(src, ref, w)[0], atol=1e-8)

"""Learnable log-domain Sinkhorn (GeoTransformer's, with dustbins) vs a float64 numpy Sinkhorn on the valid block."""

import numpy as np
import pytest
import torch
from scipy.special import logsumexp

from oaaformer.modules.matching.sinkhorn import LearnableLogOptimalTransport


def _np_sinkhorn(scores, rmask, cmask, alpha, iters):
    """Reference: drop the invalid rows/cols, run the dustbin Sinkhorn on what is left (float64).

    Returns the (n_r+1, n_c+1) log-assignment of the valid block plus dustbins.
    """
    s = scores[np.ix_(rmask, cmask)].astype(np.float64)
    nr, nc = s.shape
    Z = np.full((nr + 1, nc + 1), alpha, dtype=np.float64)
    Z[:nr, :nc] = s
    norm = -np.log(nr + nc)
    log_mu = np.r_[np.full(nr, norm), np.log(nc) + norm]
    log_nu = np.r_[np.full(nc, norm), np.log(nr) + norm]
    u, v = np.zeros(nr + 1), np.zeros(nc + 1)
    for _ in range(iters):
        u = log_mu - logsumexp(Z + v[None, :], axis=1)
        v = log_nu - logsumexp(Z + u[:, None], axis=0)
    return Z + u[:, None] + v[None, :] - norm


def _random_case(rng, M=4, K=7, L=6):
    scores = rng.normal(size=(M, K, L)) * 2.0
    rmask = rng.random((M, K)) < 0.75
    cmask = rng.random((M, L)) < 0.75
    rmask[:, 0] = True
    cmask[:, 0] = True
    rmask[0] = True  # one fully valid patch pair
    cmask[0] = True
    return scores, rmask, cmask


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_matches_numpy_reference(rng, dtype):
    scores, rmask, cmask = _random_case(rng)
    ot = LearnableLogOptimalTransport(num_iterations=100)
    with torch.no_grad():
        ot.alpha.fill_(0.7)
    out = ot(torch.from_numpy(scores).to(dtype), torch.from_numpy(rmask), torch.from_numpy(cmask)).detach()
    assert out.shape == (4, 8, 7) and out.dtype == dtype
    tol = 1e-9 if dtype == torch.float64 else 2e-4
    for b in range(4):
        ref = _np_sinkhorn(scores[b], rmask[b], cmask[b], float(ot.alpha.detach()), 100)  # alpha is float32
        rows = np.r_[np.flatnonzero(rmask[b]), 7]
        cols = np.r_[np.flatnonzero(cmask[b]), 6]
        got = out[b].double().numpy()[np.ix_(rows, cols)]
        np.testing.assert_allclose(got, ref, rtol=tol, atol=tol)
        # masked rows/cols carry no mass
        P = np.exp(out[b].double().numpy())
        assert np.all(P[np.flatnonzero(~rmask[b])] == 0)
        assert np.all(P[:, np.flatnonzero(~cmask[b])] == 0)


def test_marginals_after_iterations(rng):
    scores, rmask, cmask = _random_case(rng, M=3, K=9, L=11)
    out = (
        LearnableLogOptimalTransport(100)(torch.from_numpy(scores), torch.from_numpy(rmask), torch.from_numpy(cmask))
        .detach()
        .numpy()
    )
    P = np.exp(out)
    for b in range(3):
        nr, nc = rmask[b].sum(), cmask[b].sum()
        # the marginals mu, nu times (n_r + n_c): valid rows/cols 1, dustbins n_c / n_r, invalid 0
        mu = np.r_[rmask[b].astype(float), nc]
        nu = np.r_[cmask[b].astype(float), nr]
        np.testing.assert_allclose(P[b].sum(1), mu, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(P[b].sum(0), nu, rtol=1e-10, atol=1e-10)  # v updated last


def test_default_alpha_gradient_and_no_masks(rng):
    ot = LearnableLogOptimalTransport()
    assert ot.num_iterations == 100 and float(ot.alpha.detach()) == 1.0 and ot.alpha.dim() == 0
    scores = torch.from_numpy(rng.normal(size=(2, 5, 5))).float().requires_grad_(True)
    out = ot(scores)
    ref = _np_sinkhorn(scores.detach().double().numpy()[1], np.ones(5, bool), np.ones(5, bool), 1.0, 100)
    np.testing.assert_allclose(out[1].detach().double().numpy(), ref, rtol=2e-4, atol=2e-4)
    out[:, :5, :5].diagonal(dim1=1, dim2=2).sum().backward()
    assert scores.grad is not None and torch.isfinite(scores.grad).all()
    assert ot.alpha.grad is not None and ot.alpha.grad != 0


def test_degenerate_pairs_stay_finite():
    ot = LearnableLogOptimalTransport(20)
    scores = torch.randn(3, 4, 4)
    rmask = torch.tensor([[False] * 4, [True] * 4, [False] * 4])
    cmask = torch.tensor([[True] * 4, [False] * 4, [False] * 4])
    out = ot(scores, rmask, cmask)
    assert torch.isfinite(out).all()
    P = out.exp()
    # no valid columns: every valid row sends its mass to the dustbin column
    torch.testing.assert_close(P[1, :4, 4], torch.ones(4))
    torch.testing.assert_close(P[0, 4, :4], torch.ones(4))
    assert P[2].sum() < 1e-6


def test_bfloat16_autocast_computes_in_float32(rng):
    scores = torch.from_numpy(rng.normal(size=(2, 6, 6))).float()
    ot = LearnableLogOptimalTransport(50)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = ot(scores.bfloat16())
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, ot(scores.bfloat16().float()))


def test_errors():
    ot = LearnableLogOptimalTransport(3)
    with pytest.raises(ValueError, match="scores"):
        ot(torch.rand(4, 4))
    with pytest.raises(ValueError, match="row_masks"):
        ot(torch.rand(2, 4, 3), torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="col_masks"):
        ot(torch.rand(2, 4, 3), None, torch.ones(2, 3))
    with pytest.raises(ValueError, match="num_iterations"):
        LearnableLogOptimalTransport(0)


def _unrolled(ot, scores, rmask, cmask):
    """The iterations as plain autograd ops (200 log-sum-exp nodes): the gradient reference."""
    import oaaformer.modules.matching.sinkhorn as sk

    def plain(z, log_mu, log_nu, iters, in_place, *scaled_args):  # bad_cols, scaled: CPU speed-up only
        v = torch.zeros_like(log_nu)
        for _ in range(iters):
            u = log_mu - torch.logsumexp(z + v.unsqueeze(1), dim=2)
            v = log_nu - torch.logsumexp(z + u.unsqueeze(2), dim=1)
        return z + u.unsqueeze(2) + v.unsqueeze(1)

    original = sk._SinkhornIterations.apply
    sk._SinkhornIterations.apply = plain
    try:
        return ot(scores, rmask, cmask)
    finally:
        sk._SinkhornIterations.apply = original


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_gradient_matches_unrolled_autograd(rng, dtype):
    scores, rmask, cmask = _random_case(rng, M=5, K=7, L=6)
    rmask[3] = False  # a pair with no valid row
    cmask[4, 1:] = False
    rmask, cmask = torch.from_numpy(rmask), torch.from_numpy(cmask)
    weights = torch.from_numpy(rng.normal(size=(5, 8, 7))).to(dtype)
    weights[~torch.cat([rmask, torch.ones(5, 1, dtype=torch.bool)], 1)] = 0  # a loss on valid entries
    grads = []
    for run in (lambda o, s: o(s, rmask, cmask), lambda o, s: _unrolled(o, s, rmask, cmask)):
        ot = LearnableLogOptimalTransport(30)
        with torch.no_grad():
            ot.alpha.fill_(0.4)
        s = torch.from_numpy(scores).to(dtype).requires_grad_(True)
        out = run(ot, s)
        (out * weights).sum().backward()
        grads.append((out.detach(), s.grad, ot.alpha.grad))
    tol = 1e-10 if dtype == torch.float64 else 1e-4
    for got, want in zip(grads[0], grads[1]):
        torch.testing.assert_close(got, want, rtol=tol, atol=tol)
    assert grads[0][2] != 0 and torch.isfinite(grads[0][1]).all()


def test_gradcheck_float64(rng):
    scores = torch.from_numpy(rng.normal(size=(2, 4, 3))).requires_grad_(True)
    rmask = torch.tensor([[True, True, False, True], [True] * 4])
    cmask = torch.tensor([[True, False, True], [True] * 3])
    ot = LearnableLogOptimalTransport(8).double()
    assert torch.autograd.gradcheck(lambda s: ot(s, rmask, cmask)[:, :-1].exp(), (scores,))


def test_no_grad_forward_equals_training_forward(rng):
    scores = torch.from_numpy(rng.normal(size=(3, 6, 5))).float()
    ot = LearnableLogOptimalTransport(40)
    with torch.no_grad():
        plain = ot(scores)
    tracked = ot(scores.clone().requires_grad_(True))
    assert torch.equal(plain, tracked.detach())


def test_fused_and_in_place_log_sum_exps_agree(rng):
    """The GPU form (fused log-sum-exps) and the CPU form (in place) of the rounds, both on the CPU."""
    import oaaformer.modules.matching.sinkhorn as sk

    z = torch.from_numpy(rng.normal(size=(4, 6, 5))).requires_grad_(True)
    z.data[1, 2] = -1e12  # a masked row
    log_mu = torch.full((4, 6), -np.log(11.0), dtype=torch.float64)
    log_nu = torch.full((4, 5), -np.log(11.0), dtype=torch.float64)
    weights = torch.from_numpy(rng.normal(size=(4, 6, 5)))
    results = []
    for in_place in (True, False):
        zz = z.detach().clone().requires_grad_(True)
        out = sk._SinkhornIterations.apply(zz, log_mu, log_nu, 25, in_place)
        (out.clamp(min=-50) * weights).sum().backward()
        results.append((out.detach(), zz.grad))
    for got, want in zip(*results):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


@pytest.mark.gpu
def test_cuda_fused_path_matches_cpu_in_place_path(rng):
    """CUDA runs the rounds with fused log-sum-exps, the CPU in place: same values and gradients."""
    if not torch.cuda.is_available():
        pytest.skip("needs a CUDA device")
    scores, rmask, cmask = _random_case(rng, M=6, K=9, L=8)
    results = []
    for device in ("cpu", "cuda"):
        ot = LearnableLogOptimalTransport(50).to(device)
        s = torch.from_numpy(scores).float().to(device).requires_grad_(True)
        out = ot(s, torch.from_numpy(rmask).to(device), torch.from_numpy(cmask).to(device))
        out[:, :-1, :-1].clamp(min=-30).sum().backward()
        results.append([t.cpu() for t in (out.detach(), s.grad, ot.alpha.grad)])
    for got, want in zip(results[1], results[0]):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


def test_padding_with_masked_slots_leaves_the_result_unchanged(rng):
    """Patch tables trimmed to the largest patch (partition) and padded again to a batch's widest
    pair (the model's batched transport) give the same log-assignment on the kept slots."""
    from oaaformer.models.oaaformer import _drop_padding

    scores, rmask, cmask = _random_case(rng, M=3, K=5, L=4)
    ot = LearnableLogOptimalTransport(60).double()
    s = torch.from_numpy(scores).requires_grad_(True)
    plain = ot(s, torch.from_numpy(rmask), torch.from_numpy(cmask))
    padded_scores = torch.nn.functional.pad(s, (0, 3, 0, 2), value=7.0)  # pads are masked
    padded = ot(
        padded_scores,
        torch.nn.functional.pad(torch.from_numpy(rmask), (0, 2)),
        torch.nn.functional.pad(torch.from_numpy(cmask), (0, 3)),
    )
    assert padded.shape == (3, 8, 8)
    cropped = _drop_padding(padded, 5, 4)
    torch.testing.assert_close(cropped, plain, rtol=1e-12, atol=1e-12)
    (g_plain,) = torch.autograd.grad(plain[:, :-1, :-1].clamp(min=-40).sum(), s)
    (g_pad,) = torch.autograd.grad(cropped[:, :-1, :-1].clamp(min=-40).sum(), s)
    torch.testing.assert_close(g_pad, g_plain, rtol=1e-12, atol=1e-12)


def test_inference_rounds_equal_the_autograd_node(rng):
    """The rounds that GPU inference records as a CUDA graph give the node's forward (float64)."""
    import oaaformer.modules.matching.sinkhorn as sk

    z = torch.from_numpy(rng.normal(size=(5, 7, 6)))
    z[2, 3] = -1e12  # a masked row
    z[4, :, 1] = -1e12  # a masked column
    log_mu = torch.from_numpy(rng.normal(size=(5, 7)))
    log_nu = torch.from_numpy(rng.normal(size=(5, 6)))
    want = sk._SinkhornIterations.apply(z, log_mu, log_nu, 30, False)
    torch.testing.assert_close(sk._inference_rounds(z, log_mu, log_nu, 30), want, rtol=0, atol=1e-12)


@pytest.mark.gpu
def test_cuda_graph_replay_matches_the_eager_rounds(rng, monkeypatch):
    """GPU inference replays the rounds as CUDA graphs, padded to 64-entry buckets: the same
    log-assignment as the eager kernels for batch sizes in one bucket and across buckets, each
    result its own tensor (the replay buffer is reused), and OAAFORMER_CUDA_GRAPHS=0 stays eager."""
    import oaaformer.modules.matching.sinkhorn as sk

    ot = LearnableLogOptimalTransport(100).cuda()
    cases = []
    for m in (70, 5, 70, 128, 129):
        scores, rmask, cmask = _random_case(rng, M=m, K=9, L=8)
        cases.append(
            (torch.from_numpy(scores).float().cuda(), torch.from_numpy(rmask).cuda(), torch.from_numpy(cmask).cuda())
        )
    sk._GRAPHED_ROUNDS.clear()
    with torch.no_grad():
        monkeypatch.setenv("OAAFORMER_CUDA_GRAPHS", "0")
        eager = [ot(*c) for c in cases]
        assert not sk._GRAPHED_ROUNDS
        monkeypatch.setenv("OAAFORMER_CUDA_GRAPHS", "1")
        graphed = [ot(*c) for c in cases]
    assert len(sk._GRAPHED_ROUNDS[100]) == 3  # buckets 64, 128 and 192
    for got, want in zip(graphed, eager):
        assert got.shape == want.shape
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(graphed[0], graphed[2], rtol=0, atol=0)  # one graph, two replays
    assert graphed[0].data_ptr() != graphed[2].data_ptr()
    # training (autograd) never replays a graph
    s = torch.from_numpy(cases[1][0]).float().cuda().requires_grad_(True)
    assert not sk.GraphCache.applies(s)

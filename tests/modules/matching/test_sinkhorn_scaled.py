"""The CPU's factored Sinkhorn rounds (``sinkhorn._scaled_rounds``: exp once, two batched mat-vecs
per round) against the log-domain rounds they replace, in float64: outputs on the valid block and
the dustbins, gradients of the scores and alpha, masked entries, the fallback on wide scores."""

import pytest
import torch

from oaaformer.modules.matching import sinkhorn as sk
from oaaformer.modules.matching.sinkhorn import LearnableLogOptimalTransport


def problem(M=12, K=9, L=11, scale=3.0, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    scores = (torch.randn(M, K, L, generator=g) * scale).to(dtype)
    rows = torch.rand(M, K, generator=g) > 0.3
    cols = torch.rand(M, L, generator=g) > 0.3
    rows[:, 0] = cols[:, 0] = True
    rows[1, 1:] = False  # a patch with a single valid row
    return scores, rows, cols


def valid_block(rows, cols):
    one = torch.ones(rows.shape[0], 1, dtype=torch.bool)
    return torch.cat([rows, one], 1)[:, :, None] & torch.cat([cols, one], 1)[:, None, :]


def run(monkeypatch, scaled, scores, rows, cols, grad=False, iterations=100):
    calls = []
    original = sk._scaled_rounds

    def spy(*args):
        calls.append(True)
        return original(*args) if scaled else False

    monkeypatch.setattr(sk, "_scaled_rounds", spy)
    torch.manual_seed(0)
    ot = LearnableLogOptimalTransport(iterations).to(scores.dtype)
    with torch.set_grad_enabled(grad):
        s = scores.clone().requires_grad_(grad)
        out = ot(s, rows, cols)
        grads = None
        if grad:
            w = torch.randn(out.shape, generator=torch.Generator().manual_seed(1), dtype=out.dtype)
            (out * valid_block(rows, cols) * w).sum().backward()
            grads = (s.grad.clone(), ot.alpha.grad.clone())
    monkeypatch.undo()
    assert calls  # the CPU path asked for the factored rounds
    return out.detach(), grads


@pytest.mark.parametrize("iterations", [1, 7, 100])
def test_scaled_rounds_equal_log_domain_float64(monkeypatch, iterations):
    scores, rows, cols = problem()
    fast, _ = run(monkeypatch, True, scores, rows, cols, iterations=iterations)
    ref, _ = run(monkeypatch, False, scores, rows, cols, iterations=iterations)
    valid = valid_block(rows, cols)
    assert (fast - ref)[valid].abs().max().item() < 1e-10
    assert fast[~valid].max().item() < -1e11 and ref[~valid].max().item() < -1e11


def test_scaled_rounds_gradients_equal_log_domain_float64(monkeypatch):
    scores, rows, cols = problem(seed=3)
    _, (gs_fast, ga_fast) = run(monkeypatch, True, scores, rows, cols, grad=True)
    _, (gs_ref, ga_ref) = run(monkeypatch, False, scores, rows, cols, grad=True)
    assert (gs_fast - gs_ref).abs().max().item() < 1e-10
    assert abs(ga_fast.item() - ga_ref.item()) < 1e-10 * max(1.0, abs(ga_ref.item()))


def test_scaled_rounds_float32_close(monkeypatch):
    scores, rows, cols = problem(M=64, K=40, L=40, seed=5, dtype=torch.float32)
    fast, _ = run(monkeypatch, True, scores, rows, cols)
    ref, _ = run(monkeypatch, False, scores.double(), rows, cols)
    valid = valid_block(rows, cols)
    assert (fast.double() - ref)[valid].abs().max().item() < 1e-4


def test_underflow_check_falls_back_to_log_domain(monkeypatch):
    """A factored sum below the floor makes the rounds report failure and the log-domain rounds run
    (floor raised here so that every sum is "too small")."""
    scores, rows, cols = problem(seed=7)
    assert sk._scaled_rounds(*_args(scores, rows, cols))
    monkeypatch.setitem(sk._SCALED_FLOOR, torch.float64, 50.0)
    assert not sk._scaled_rounds(*_args(scores, rows, cols))
    fast, _ = run(monkeypatch, True, scores, rows, cols)
    monkeypatch.undo()
    ref, _ = run(monkeypatch, False, scores, rows, cols)
    assert torch.equal(fast, ref)


@pytest.mark.parametrize("scale", [3.0, 30.0, 1000.0])
def test_float32_as_accurate_as_log_domain(monkeypatch, scale):
    """float32 (scores spread over up to thousands of nats): the factored rounds are as close to the
    float64 log-domain rounds as the float32 log-domain rounds they replace."""
    scores, rows, cols = problem(scale=scale, seed=7, dtype=torch.float32)
    fast, _ = run(monkeypatch, True, scores, rows, cols)
    log32, _ = run(monkeypatch, False, scores, rows, cols)
    ref, _ = run(monkeypatch, False, scores.double(), rows, cols)
    valid = valid_block(rows, cols)
    err_fast = (fast.double() - ref)[valid].abs().max().item()
    err_log = (log32.double() - ref)[valid].abs().max().item()
    assert err_fast <= 2 * err_log + 1e-6 * ref[valid].abs().max().item()


def _args(scores, rows, cols):
    """Inputs of _scaled_rounds as LearnableLogOptimalTransport builds them (alpha = 1)."""
    M, K, L = scores.shape
    ot = LearnableLogOptimalTransport(5)
    captured = {}
    original = sk._SinkhornIterations.apply

    def grab(z, log_mu, log_nu, T, in_place, bad_cols, scaled):
        captured.update(z=z, log_mu=log_mu, log_nu=log_nu, bad_cols=bad_cols)
        return original(z, log_mu, log_nu, T, in_place, bad_cols, False)

    sk._SinkhornIterations.apply = grab
    try:
        with torch.no_grad():
            ot(scores, rows, cols)
    finally:
        sk._SinkhornIterations.apply = original
    z = captured["z"]
    rows_t = [torch.empty(M, K + 1, dtype=z.dtype)]
    cols_t = [torch.empty(M, L + 1, dtype=z.dtype)]
    us = [torch.empty(M, K + 1, dtype=z.dtype)]
    vs = [torch.zeros(M, L + 1, dtype=z.dtype), torch.empty(M, L + 1, dtype=z.dtype)]
    return z, captured["log_mu"], captured["log_nu"], 5, 1, captured["bad_cols"], rows_t, cols_t, us, vs

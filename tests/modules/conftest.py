"""Shared check of the modules' ``forward_pairs`` (padded batch of pairs) against their per-pair path."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture
def assert_pairs_match_single():
    """``check(module, single, batched, weights)``: ``single`` and ``batched`` are the per-pair
    outputs ``[(ref_out, src_out)] * B`` of the two paths; both must agree (float64 tolerances) in
    value and in the gradients of ``sum(w * out)`` (``weights``: ref outputs, then src outputs)
    with respect to every parameter of ``module``."""

    def loss_and_grads(module, outputs, weights):
        flat = [o[0] for o in outputs] + [o[1] for o in outputs]
        loss = sum((w * o).sum() for w, o in zip(weights, flat))
        module.zero_grad()
        loss.backward()
        return flat, {k: p.grad.clone() for k, p in module.named_parameters()}

    def check(module, single, batched, weights):
        want_out, want_grads = loss_and_grads(module, single, weights)
        got_out, got_grads = loss_and_grads(module, batched, weights)
        for a, b in zip(got_out, want_out):
            assert a.shape == b.shape
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
        for k in want_grads:
            torch.testing.assert_close(got_grads[k], want_grads[k], rtol=1e-9, atol=1e-10, msg=k)

    return check

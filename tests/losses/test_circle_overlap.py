"""Coarse circle loss and overlap BCE (paper Section 3.5) against float64 loop references."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from oaaformer import losses
from oaaformer.losses import overlap_aware_circle_loss, overlap_bce, overlap_loss


def lse(v):
    m = max(v)
    return m + math.log(sum(math.exp(x - m) for x in v))


def circle_reference(hq, hp, pairs, cfg, strict=False):
    a, b = hq.shape[0], hp.shape[0]
    o = np.zeros((a, b))
    for (r, s), v in pairs.items():
        o[r, s] = v
    d = np.sqrt(np.maximum(2 - 2 * hq @ hp.T, 1e-12))
    g = cfg["gamma"]

    def term(idx_iter):
        lp, ln, has_p, has_n = [], [], False, False
        for r, s in idx_iter:
            pos, neg = o[r, s] > 0.1, o[r, s] == 0
            wp = math.sqrt(o[r, s]) * max(0.0, d[r, s] - cfg["op"]) if pos else 0.0
            wn = max(0.0, cfg["on"] - d[r, s]) if neg else 0.0
            if pos or not strict:
                lp.append(g * wp * (d[r, s] - cfg["dp"]))
            if neg or not strict:
                ln.append(g * wn * (cfg["dn"] - d[r, s]))
            has_p |= pos
            has_n |= neg
        if not (has_p and has_n):
            return None
        x = lse(lp) + lse(ln)
        return math.log1p(math.exp(x)) / g

    rows = [t for t in (term([(r, s) for s in range(b)]) for r in range(a)) if t is not None]
    cols = [t for t in (term([(r, s) for r in range(a)]) for s in range(b)) if t is not None]
    return (np.mean(rows) + np.mean(cols)) / 2


@pytest.mark.parametrize("strict", [False, True])
def test_circle_loss_reference(rng, strict):
    hq = F.normalize(torch.from_numpy(rng.normal(size=(9, 6))), dim=1)
    hp = F.normalize(torch.from_numpy(rng.normal(size=(7, 6))), dim=1)
    pairs = {(0, 0): 0.5, (0, 3): 0.05, (2, 1): 0.9, (4, 4): 0.3, (4, 5): 0.12, (8, 6): 0.2}
    idx = torch.tensor(list(pairs.keys()))
    ov = torch.tensor(list(pairs.values()), dtype=torch.float64)
    cfg = dict(dp=0.1, dn=1.4, op=0.1, on=1.4, gamma=24.0)
    loss = overlap_aware_circle_loss(hq, hp, idx, ov, 0.1, 1.4, 0.1, 1.4, 24.0, 0.1, strict)
    assert float(loss) == pytest.approx(circle_reference(hq.numpy(), hp.numpy(), pairs, cfg, strict), rel=1e-9)


def test_circle_loss_gradient_and_empty(rng):
    hq = F.normalize(torch.from_numpy(rng.normal(size=(5, 4))), dim=1).requires_grad_()
    hp = F.normalize(torch.from_numpy(rng.normal(size=(5, 4))), dim=1).requires_grad_()
    loss = overlap_aware_circle_loss(hq, hp, torch.tensor([[1, 2]]), torch.tensor([0.6], dtype=torch.float64))
    loss.backward()
    assert torch.isfinite(hq.grad).all() and hq.grad.abs().sum() > 0
    # identical features (distance 0) stay finite
    h = torch.eye(3, dtype=torch.float64, requires_grad=True)
    overlap_aware_circle_loss(h, h, torch.tensor([[0, 0]]), torch.tensor([0.7], dtype=torch.float64)).backward()
    assert torch.isfinite(h.grad).all()
    # no positive pair: zero, attached
    z = overlap_aware_circle_loss(hq, hp, torch.zeros((0, 2), dtype=torch.long), torch.zeros(0, dtype=torch.float64))
    assert float(z.detach()) == 0.0 and z.requires_grad


def test_overlap_bce_reference():
    o = torch.tensor([0.9, 0.2, 0.0, 1.0, 0.6], dtype=torch.float64)
    y = torch.tensor([1.0, 0.0, 1.0, 1.0, 0.0], dtype=torch.float64)
    m = torch.tensor([True, True, True, True, False])
    eps = 1e-7
    c = np.clip(o.numpy(), eps, 1 - eps)
    ref = -np.mean([math.log(c[0]), math.log(1 - c[1]), math.log(c[2]), math.log(c[3])])
    assert float(overlap_bce(o, y, m)) == pytest.approx(ref, rel=1e-12)
    ref_w = -np.mean([2 * math.log(c[0]), math.log(1 - c[1]), 2 * math.log(c[2]), 2 * math.log(c[3])])
    assert float(overlap_bce(o, y, m, pos_weight=2.0)) == pytest.approx(ref_w, rel=1e-12)
    both = overlap_loss(o, o[:3], y, y[:3], m, None)
    assert float(both) == pytest.approx(0.5 * (ref + float(overlap_bce(o[:3], y[:3]))), rel=1e-12)
    with pytest.raises(ValueError):
        overlap_bce(o, y[:2])


def _random_pair(rng, a, b, num_gt):
    ref = F.normalize(torch.from_numpy(rng.normal(size=(a, 16))), dim=1)
    src = F.normalize(torch.from_numpy(rng.normal(size=(b, 16))), dim=1)
    flat = rng.choice(a * b, size=num_gt, replace=False)
    gt = torch.from_numpy(np.stack([flat // b, flat % b], 1)).long()
    overlaps = torch.from_numpy(rng.uniform(0.0, 1.0, size=num_gt))
    return ref, src, gt, overlaps


@pytest.mark.parametrize("strict", [False, True])
def test_circle_loss_of_pairs_equals_per_pair_losses(rng, strict):
    """One padded pass over pairs of different sizes (one without any GT pair, one with GT pairs
    below the positive overlap only) equals each pair's loss, in value and gradient (float64)."""
    pairs = [
        _random_pair(rng, 7, 5, 9),
        _random_pair(rng, 4, 9, 0),
        _random_pair(rng, 10, 3, 6),
        _random_pair(rng, 3, 4, 2),
    ]
    pairs[3] = (*pairs[3][:3], torch.full((2,), 0.05, dtype=torch.float64))
    feats = [(r.clone().requires_grad_(True), s.clone().requires_grad_(True)) for r, s, _, _ in pairs]
    got = losses.overlap_aware_circle_loss_pairs(
        [f[0] for f in feats], [f[1] for f in feats], [p[2] for p in pairs], [p[3] for p in pairs], strict_mask=strict
    )
    want = torch.stack(
        [overlap_aware_circle_loss(r, s, p[2], p[3], strict_mask=strict) for (r, s), p in zip(feats, pairs)]
    )
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)
    w = want.detach()
    assert w[1].item() == 0.0 and w[3].item() == 0.0 and w[0].item() > 0
    weights = torch.tensor([1.0, 2.0, -0.5, 3.0], dtype=torch.float64)
    g_got = torch.autograd.grad((got * weights).sum(), [t for f in feats for t in f])
    g_want = torch.autograd.grad((want * weights).sum(), [t for f in feats for t in f])
    for a, b in zip(g_got, g_want):
        assert torch.isfinite(a).all()
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)


def test_overlap_loss_of_pairs_equals_per_pair_losses(rng):
    sizes = [(6, 4), (3, 8), (5, 5)]
    args = []
    for a, b in sizes:
        ref_s = torch.from_numpy(rng.uniform(size=a)).requires_grad_(True)
        src_s = torch.from_numpy(rng.uniform(size=b)).requires_grad_(True)
        args.append(
            (
                ref_s,
                src_s,
                torch.from_numpy(rng.random(a) < 0.5),
                torch.from_numpy(rng.random(b) < 0.5),
                torch.from_numpy(rng.random(a) < 0.7),
                torch.from_numpy(rng.random(b) < 0.7),
            )
        )
    args[2] = (*args[2][:4], torch.zeros(5, dtype=torch.bool), args[2][5])  # a cloud with no valid superpoint
    got = losses.overlap_loss_pairs(*[[a[i] for a in args] for i in range(6)], pos_weight=2.0)
    want = torch.stack([overlap_loss(*a, pos_weight=2.0) for a in args])
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    inputs = [t for a in args for t in a[:2]]
    for x, y in zip(torch.autograd.grad(got.sum(), inputs), torch.autograd.grad(want.sum(), inputs)):
        torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-12)

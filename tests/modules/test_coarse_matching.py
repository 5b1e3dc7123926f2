"""Coarse matching (soft matching and GeoTransformer's top-k) against loop-wise numpy references and hand-made cases."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from oaaformer.modules.coarse_matching import dual_topk_matching, soft_matching


def smm_reference(hq, hp, pq, pp, mq, mp, oq, op, tau, theta_m, k, theta_o):
    """Straightforward float64 SMM: dicts and loops (paper Eqs. 5-6 and the filters, no guards)."""
    ri, si = np.flatnonzero(mq), np.flatnonzero(mp)
    d2 = np.array([[np.sum((hq[j] - hp[i]) ** 2) for i in si] for j in ri])
    logit = -d2 / tau
    s0 = np.exp(logit - logit.max(0)) / np.exp(logit - logit.max(0)).sum(0)  # over ref
    s1 = np.exp(logit - logit.max(1, keepdims=True))
    s1 /= s1.sum(1, keepdims=True)  # over src

    def knn(pts, c):
        d = np.linalg.norm(pts - pts[c], axis=1)
        d[c] = np.inf
        return list(np.argsort(d, kind="stable")[: min(k, len(pts) - 1)])

    out = {}
    for c in range(len(si)):  # source side
        j = int(np.argmax(logit[:, c]))
        for r in [j] + knn(pq[ri], j):
            if s0[r, c] >= theta_m:
                out[(r, c)] = max(s0[r, c], s1[r, c])
    for r in range(len(ri)):  # target side
        i = int(np.argmax(logit[r]))
        for c in [i] + knn(pp[si], i):
            if s1[r, c] >= theta_m:
                out[(r, c)] = max(s0[r, c], s1[r, c])
    res = sorted(
        (ri[r], si[c], v) for (r, c), v in out.items() if oq is None or (oq[ri[r]] > theta_o and op[si[c]] > theta_o)
    )
    return res


def _case(rng, a=14, b=11, d=8):
    hq = F.normalize(torch.from_numpy(rng.normal(size=(a, d))), dim=1)
    # src features: noisy copies of some ref features so that clear matches exist
    base = hq[rng.integers(0, a, b)]
    hp = F.normalize(base + 0.15 * torch.from_numpy(rng.normal(size=(b, d))), dim=1)
    pq = torch.from_numpy(rng.normal(size=(a, 3)))
    pp = torch.from_numpy(rng.normal(size=(b, 3)))
    mq = torch.ones(a, dtype=torch.bool)
    mp = torch.ones(b, dtype=torch.bool)
    mq[3] = False
    mp[0] = False
    return hq, hp, pq, pp, mq, mp


@pytest.mark.parametrize("tau,with_overlap", [(0.1, False), (0.1, True), (0.5, False), (1.0, True)])
def test_smm_matches_reference(rng, tau, with_overlap):
    hq, hp, pq, pp, mq, mp = _case(rng)
    oq = torch.from_numpy(rng.uniform(size=14)) if with_overlap else None
    op = torch.from_numpy(rng.uniform(size=11)) if with_overlap else None
    res = soft_matching(
        hq, hp, pq, pp, mq, mp, oq, op, tau=tau, theta_m=0.05, k_s=3, theta_o=0.5, max_coarse=1024, fallback_k=5
    )
    ref = smm_reference(
        hq.numpy(),
        hp.numpy(),
        pq.numpy(),
        pp.numpy(),
        mq.numpy(),
        mp.numpy(),
        None if oq is None else oq.numpy(),
        None if op is None else op.numpy(),
        tau,
        0.05,
        3,
        0.5,
    )
    if not ref:
        assert res.fallback
        return
    assert not res.fallback
    assert res.matches.tolist() == [[r, s] for r, s, _ in ref]
    np.testing.assert_allclose(res.scores.numpy(), [v for _, _, v in ref], rtol=1e-9)
    assert 3 not in res.matches[:, 0].tolist() and 0 not in res.matches[:, 1].tolist()


def test_smm_hand_case():
    """Two identical clouds of 3 well-separated features: the one-to-one diagonal survives,
    off-diagonal pairs fall below theta_m."""
    h = torch.eye(3, dtype=torch.float64)
    p = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=torch.float64)
    m = torch.ones(3, dtype=torch.bool)
    res = soft_matching(h, h, p, p, m, m, tau=0.1, theta_m=0.05, k_s=1)
    assert res.matches.tolist() == [[0, 0], [1, 1], [2, 2]]
    # S_0(j=i) = 1 / (1 + 2 exp(-2/0.1))
    np.testing.assert_allclose(res.scores.numpy(), 1.0 / (1.0 + 2.0 * np.exp(-20.0)), rtol=1e-12)
    # the overlap filter removes superpoint 1 of the source
    res = soft_matching(
        h,
        h,
        p,
        p,
        m,
        m,
        torch.ones(3, dtype=torch.float64),
        torch.tensor([0.9, 0.2, 0.9], dtype=torch.float64),
        tau=0.1,
        k_s=1,
    )
    assert res.matches.tolist() == [[0, 0], [2, 2]]


def test_smm_cap_and_fallback(rng):
    hq, hp, pq, pp, mq, mp = _case(rng)
    full = soft_matching(hq, hp, pq, pp, mq, mp, tau=1.0, theta_m=0.0, k_s=3)
    assert full.matches.shape[0] > 4
    capped = soft_matching(hq, hp, pq, pp, mq, mp, tau=1.0, theta_m=0.0, k_s=3, max_coarse=4)
    assert capped.matches.shape[0] == 4 and capped.num_raw == full.matches.shape[0]
    keys = capped.matches[:, 0] * 100 + capped.matches[:, 1]
    assert torch.equal(keys, torch.sort(keys)[0])  # still (ref, src) ordered
    assert torch.equal(torch.sort(capped.scores)[0], torch.sort(full.scores)[0][-4:])
    # theta_m above 1 can never fire: the GeoTr top-k fallback is used and flagged
    fb = soft_matching(hq, hp, pq, pp, mq, mp, tau=0.1, theta_m=1.5, k_s=3, fallback_k=6)
    ref = dual_topk_matching(hq, hp, mq, mp, 6)
    assert fb.fallback and torch.equal(fb.matches, ref.matches)


def dual_reference(hq, hp, mq, mp, k, oq=None, op=None, theta_o=0.5):
    ri, si = np.flatnonzero(mq), np.flatnonzero(mp)
    s = np.exp(-np.array([[np.sum((hq[j] - hp[i]) ** 2) for i in si] for j in ri]))
    s = (s / s.sum(1, keepdims=True)) * (s / s.sum(0, keepdims=True))
    cand = [
        (s[r, c], ri[r], si[c])
        for r in range(len(ri))
        for c in range(len(si))
        if oq is None or (oq[ri[r]] > theta_o and op[si[c]] > theta_o)
    ]
    cand.sort(key=lambda t: -t[0])
    return cand[:k]


@pytest.mark.parametrize("with_overlap", [False, True])
def test_dual_topk_matches_reference(rng, with_overlap):
    hq, hp, _, _, mq, mp = _case(rng)
    oq = torch.from_numpy(rng.uniform(size=14)) if with_overlap else None
    op = torch.from_numpy(rng.uniform(size=11)) if with_overlap else None
    res = dual_topk_matching(hq, hp, mq, mp, 9, oq, op)
    ref = dual_reference(
        hq.numpy(),
        hp.numpy(),
        mq.numpy(),
        mp.numpy(),
        9,
        None if oq is None else oq.numpy(),
        None if op is None else op.numpy(),
    )
    assert res.matches.tolist() == [[r, c] for _, r, c in ref]
    np.testing.assert_allclose(res.scores.numpy(), [v for v, _, _ in ref], rtol=1e-9)
    # asking for more than exist returns all of them
    assert dual_topk_matching(hq, hp, mq, mp, 10**6).matches.shape[0] == 13 * 10

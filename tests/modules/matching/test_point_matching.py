"""Patch gathering and hard matching against brute-force python/numpy references."""

import math

import numpy as np
import pytest
import torch

from oaaformer.modules.matching.point_matching import (
    PAD_COORDINATE,
    PatchBatch,
    extract_correspondences,
    gather_patches,
    patch_similarity,
    scatter_region_features,
)
from oaaformer.modules.matching.sinkhorn import LearnableLogOptimalTransport


def _cloud(rng, a, K, m, d):
    perm = rng.permutation(m)
    idx = np.full((a, K), m, dtype=np.int64)
    mask = np.zeros((a, K), dtype=bool)
    pos = 0
    for j in range(a):
        cnt = min(int(rng.integers(1, K + 1)), m - pos)
        idx[j, :cnt] = perm[pos : pos + cnt]
        mask[j, :cnt] = True
        pos += cnt
    pts = rng.normal(size=(m, 3)).astype(np.float32)
    feats = rng.normal(size=(m, d)).astype(np.float32)
    return idx, mask, pts, feats


def test_gather_patches_vs_loops_with_region_fallback(rng):
    d = 6
    ri, rm, rp, rf = _cloud(rng, a=7, K=4, m=25, d=d)
    si, sm, sp, sf = _cloud(rng, a=5, K=3, m=14, d=d)
    matches = np.array([[0, 1], [3, 3], [6, 0], [3, 4]], dtype=np.int64)
    ref_region = np.array([1, 4, 5, 17, 20], dtype=np.int64)
    ref_region_feats = rng.normal(size=(5, d)).astype(np.float32)
    T = torch.from_numpy
    rf_t = T(rf).requires_grad_(True)
    rrf_t = T(ref_region_feats).requires_grad_(True)
    pb = gather_patches(
        T(matches),
        T(ri),
        T(rm),
        T(si),
        T(sm),
        T(rp),
        T(sp),
        rf_t,
        T(sf),
        ref_region=T(ref_region),
        ref_region_feats=rrf_t,
    )
    assert isinstance(pb, PatchBatch)
    assert pb.ref_points.shape == (4, 4, 3) and pb.src_points.shape == (4, 3, 3)
    assert pb.ref_feats.shape == (4, 4, d) and pb.src_feats.shape == (4, 3, d)
    lookup = {int(p): k for k, p in enumerate(ref_region)}
    for c, (j, i) in enumerate(matches):
        for s in range(4):
            p = ri[j, s]
            assert pb.ref_indices[c, s] == p and pb.ref_masks[c, s] == rm[j, s]
            if rm[j, s]:
                np.testing.assert_array_equal(pb.ref_points[c, s].numpy(), rp[p])
                want = ref_region_feats[lookup[p]] if p in lookup else rf[p]
                np.testing.assert_array_equal(pb.ref_feats[c, s].detach().numpy(), want)
            else:
                assert torch.all(pb.ref_points[c, s] == PAD_COORDINATE)
                assert torch.all(pb.ref_feats[c, s] == 0)
        for s in range(3):
            p = si[i, s]
            assert pb.src_indices[c, s] == p and pb.src_masks[c, s] == sm[i, s]
            if sm[i, s]:
                np.testing.assert_array_equal(pb.src_feats[c, s].numpy(), sf[p])  # no src region
    # gradients flow to the LTM features of the region and to backbone features outside it
    pb.ref_feats.sum().backward()
    used = {int(ri[j, s]) for j, _ in matches for s in range(4) if rm[j, s]}
    for k, p in enumerate(ref_region):
        assert (rrf_t.grad[k] != 0).all() == (int(p) in used)
    for p in range(25):
        expect = p in used and p not in lookup
        assert bool((rf_t.grad[p] != 0).any()) == expect


def test_scatter_region_features():
    f = torch.zeros(5, 2)
    out = scatter_region_features(f, torch.tensor([3, 0]), torch.tensor([[1.0, 2.0], [3.0, 4.0]]))
    assert out.tolist() == [[3, 4], [0, 0], [0, 0], [1, 2], [0, 0]] and torch.all(f == 0)
    assert scatter_region_features(f, None, None) is f
    with pytest.raises(ValueError, match="region_feats"):
        scatter_region_features(f, torch.tensor([1]), torch.zeros(2, 2))


def test_patch_similarity(rng):
    a, b = rng.normal(size=(3, 4, 8)), rng.normal(size=(3, 5, 8))
    got = patch_similarity(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    for m in range(3):
        np.testing.assert_allclose(got[m], a[m] @ b[m].T / math.sqrt(8), rtol=1e-12)


def _brute_matches(pi, rmask, cmask, k, thr, mutual):
    out = []
    M, K, L = pi.shape
    for b in range(M):
        row_sets = [set(np.argsort(-pi[b, i])[: min(k, L)]) for i in range(K)]
        col_sets = [set(np.argsort(-pi[b, :, j])[: min(k, K)]) for j in range(L)]
        for i in range(K):
            for j in range(L):
                r = j in row_sets[i] and pi[b, i, j] > thr
                c = i in col_sets[j] and pi[b, i, j] > thr
                ok = (r and c) if mutual else (r or c)
                if ok and rmask[b, i] and cmask[b, j]:
                    out.append((b, i, j))
    return out


def _patches(rng, M, K, L):
    rmask = rng.random((M, K)) < 0.8
    cmask = rng.random((M, L)) < 0.8
    rp = rng.normal(size=(M, K, 3)).astype(np.float32)
    sp = rng.normal(size=(M, L, 3)).astype(np.float32)
    ridx = rng.permutation(1000)[: M * K].reshape(M, K)
    sidx = rng.permutation(1000)[: M * L].reshape(M, L)
    T = torch.from_numpy
    return PatchBatch(T(rp), T(sp), T(rmask), T(cmask), T(ridx), T(sidx), torch.zeros(M, K, 1), torch.zeros(M, L, 1))


@pytest.mark.parametrize("mutual", [True, False])
@pytest.mark.parametrize("k,thr", [(3, 0.05), (1, 0.0), (2, 0.15), (9, 0.05)])
def test_extraction_vs_brute_force(rng, mutual, k, thr):
    M, K, L = 5, 6, 7
    pb = _patches(rng, M, K, L)
    # distinct random "probabilities" in (0, 0.3); dustbins hold arbitrary values
    log_assign = np.log(rng.uniform(1e-4, 0.3, size=(M, K + 1, L + 1)))
    corr = extract_correspondences(torch.from_numpy(log_assign).float(), pb, topk=k, threshold=thr, mutual=mutual)
    pi = np.exp(torch.from_numpy(log_assign).float().double().numpy())[:, :K, :L]
    expected = _brute_matches(pi, pb.ref_masks.numpy(), pb.src_masks.numpy(), k, thr, mutual)
    assert len(corr.corr_patch) == len(expected) > 0
    for c, (b, i, j) in enumerate(expected):  # same (patch, ref, src) order
        assert corr.corr_patch[c] == b
        assert corr.ref_corr_indices[c] == pb.ref_indices[b, i]
        assert corr.src_corr_indices[c] == pb.src_indices[b, j]
        assert torch.equal(corr.ref_corr_points[c], pb.ref_points[b, i])
        assert torch.equal(corr.src_corr_points[c], pb.src_points[b, j])
        assert corr.corr_scores[c] == pytest.approx(pi[b, i, j], rel=1e-6)
    assert corr.corr_patch.dtype == torch.int64 and corr.ref_corr_indices.dtype == torch.int64


def test_mutual_is_subset_and_end_to_end_on_sinkhorn(rng):
    M, K = 4, 8
    pb = _patches(rng, M, K, K)
    feats_r = torch.from_numpy(rng.normal(size=(M, K, 16))).float()
    feats_s = feats_r + 0.1 * torch.from_numpy(rng.normal(size=(M, K, 16))).float()  # near-identity
    log_assign = LearnableLogOptimalTransport(100)(patch_similarity(feats_r, feats_s) * 4, pb.ref_masks, pb.src_masks)
    assert log_assign.requires_grad
    mutual = extract_correspondences(log_assign, pb, topk=3, threshold=0.05, mutual=True)
    union = extract_correspondences(log_assign, pb, topk=3, threshold=0.05, mutual=False)
    assert not mutual.corr_scores.requires_grad

    def key(c):
        return set(zip(c.corr_patch.tolist(), c.ref_corr_indices.tolist(), c.src_corr_indices.tolist()))

    assert key(mutual) <= key(union) and len(mutual.corr_patch) > 0
    # near-identical features -> (almost) every valid same-slot pair is a mutual match
    both = [
        (b, int(pb.ref_indices[b, i]), int(pb.src_indices[b, i]))
        for b in range(M)
        for i in range(K)
        if pb.ref_masks[b, i] and pb.src_masks[b, i]
    ]
    assert sum(t in key(mutual) for t in both) >= 0.9 * len(both)
    assert torch.all(mutual.corr_scores > 0.05) and torch.all(mutual.corr_scores <= 1.0 + 1e-5)


def test_extraction_errors_and_empty(rng):
    pb = _patches(rng, 2, 3, 3)
    with pytest.raises(ValueError, match="dustbins"):
        extract_correspondences(torch.zeros(2, 3, 3), pb)
    with pytest.raises(ValueError, match="topk"):
        extract_correspondences(torch.zeros(2, 4, 4), pb, topk=0)
    corr = extract_correspondences(torch.full((2, 4, 4), -20.0), pb)  # nothing above threshold
    assert corr.ref_corr_points.shape == (0, 3) and corr.corr_patch.shape == (0,)


def test_patch_similarity_is_float32_under_bf16_autocast(rng):
    a, b = rng.normal(size=(3, 16, 64)), rng.normal(size=(3, 12, 64))
    ta, tb = torch.from_numpy(a).float(), torch.from_numpy(b).float()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = patch_similarity(ta, tb)
    assert got.dtype == torch.float32
    want = np.einsum("mkd,mld->mkl", a, b) / 8.0
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5, atol=1e-5)  # bf16 would be off by ~1e-2

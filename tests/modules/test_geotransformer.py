"""Coarse level (paper Section 3.2): sinusoidal code, GSE indices vs brute force, rigid invariance,
row-blocked embedding and attention vs explicit reference formulas."""

import math

import numpy as np
import pytest
import torch

from oaaformer.modules.geotransformer import (
    GeometricStructureEmbedding,
    GeometricTransformer,
    MultiHeadAttention,
    TransformerLayer,
    angle_knn,
    embedding_indices,
    sinusoidal_embedding,
)


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def test_sinusoidal_interleaved():
    u = torch.tensor([0.0, 1.5, -2.0])
    e = sinusoidal_embedding(u, 8).numpy()
    for a, val in enumerate(u.numpy()):
        for i in range(4):
            w = 10000.0 ** (-2 * i / 8)
            assert e[a, 2 * i] == pytest.approx(math.sin(val * w), abs=1e-6)
            assert e[a, 2 * i + 1] == pytest.approx(math.cos(val * w), abs=1e-6)


def test_embedding_indices_bruteforce(rng):
    pts = rng.normal(size=(12, 3))
    sigma_d, sigma_a, k = 0.2, 15.0, 3
    knn = angle_knn(torch.from_numpy(pts), k).numpy()
    rho, alpha = embedding_indices(torch.from_numpy(pts), torch.from_numpy(knn), 0, 12, sigma_d, sigma_a)
    for i in range(12):
        d = np.linalg.norm(pts - pts[i], axis=1)
        d[i] = np.inf
        assert sorted(knn[i]) == sorted(np.argsort(d)[:k])
        for j in range(12):
            assert rho[i, j] == pytest.approx(np.linalg.norm(pts[i] - pts[j]) / sigma_d, rel=1e-9)
            for m_i, m in enumerate(knn[i]):
                a, b = pts[m] - pts[i], pts[j] - pts[i]
                ang = math.atan2(np.linalg.norm(np.cross(a, b)), a @ b)
                assert alpha[i, j, m_i] == pytest.approx(ang * 180 / (math.pi * sigma_a), abs=1e-9)


def test_angle_knn_ties_lower_index():
    pts = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, 0, 5.0]])
    assert angle_knn(pts, 2)[0].tolist() == [1, 2]
    assert angle_knn(pts[:2], 3).shape == (2, 1)  # k' = n - 1


def test_gse_rigid_invariance(rng):
    torch.manual_seed(0)
    gse = GeometricStructureEmbedding(32, 0.2, 15.0, 3).double()
    pts = rng.normal(scale=0.5, size=(20, 3))
    moved = pts @ random_rotation(rng).T + rng.normal(size=3)
    a = gse(torch.from_numpy(pts))
    b = gse(torch.from_numpy(moved))
    assert a.shape == (20, 20, 32)
    torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-8)
    # and it is not trivially constant: a non-rigid change does alter it
    c = gse(torch.from_numpy(pts * np.array([1.0, 1.3, 1.0])))
    assert (a - c).abs().max() > 1e-3


def test_gse_block_rows_equal_full(rng):
    torch.manual_seed(0)
    gse = GeometricStructureEmbedding(16, 0.2, 15.0, 3)
    pts = torch.from_numpy(rng.normal(size=(15, 3)).astype(np.float32))
    full = gse(pts)
    lazy = gse.provider(pts, cache=False)
    torch.testing.assert_close(torch.cat([lazy.rows(0, 4), lazy.rows(4, 15)]), full)
    # explicit formula: W_D e(rho) + max_m W_A e(alpha_m)
    rho, alpha = embedding_indices(pts, lazy.knn, 0, 15, 0.2, 15.0)
    ref = gse.proj_d(sinusoidal_embedding(rho, 16)) + gse.proj_a(sinusoidal_embedding(alpha, 16)).max(dim=2)[0]
    torch.testing.assert_close(full, ref, rtol=1e-5, atol=1e-5)


def attention_reference(att: MultiHeadAttention, x, mem, r=None):
    """Explicit per-head attention with the embedding projected by W_P (GeoTr form)."""
    h, c = att.num_heads, att.head_dim
    q = att.proj_q(x).view(-1, h, c)
    k = att.proj_k(mem).view(-1, h, c)
    v = att.proj_v(mem).view(-1, h, c)
    e = torch.einsum("nhc,mhc->hnm", q, k)
    if r is not None:
        p = att.proj_p(r).view(r.shape[0], r.shape[1], h, c)  # (n, m, h, c)
        e = e + torch.einsum("nhc,nmhc->hnm", q, p)
    a = torch.softmax(e / math.sqrt(c), dim=-1)
    return torch.einsum("hnm,mhc->nhc", a, v).reshape(x.shape[0], -1)


def test_geometric_attention_matches_explicit(rng):
    torch.manual_seed(0)
    d, heads = 16, 4
    gse = GeometricStructureEmbedding(d, 0.2, 15.0, 3)
    att = MultiHeadAttention(d, heads, position=True)
    pts = torch.from_numpy(rng.normal(size=(11, 3)).astype(np.float32))
    x = torch.randn(11, d)
    cached = gse.provider(pts, cache=True)
    ref = attention_reference(att, x, x, cached.full())
    torch.testing.assert_close(att(x, x, cached), ref, rtol=1e-4, atol=1e-5)
    # row blocks with on-the-fly embedding rows give the same output
    att.block_elements = 600
    lazy = gse.provider(pts, cache=False)
    assert lazy.rows_per_block(att.block_elements) < 11
    torch.testing.assert_close(att(x, x, lazy), ref, rtol=1e-4, atol=1e-5)
    # cross attention (no position term)
    cross = MultiHeadAttention(d, heads)
    mem = torch.randn(7, d)
    torch.testing.assert_close(cross(x, mem), attention_reference(cross, x, mem), rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError):
        cross(x, x, cached)


def test_transformer_layer_structure():
    torch.manual_seed(0)
    layer = TransformerLayer(8, 2)
    x, m = torch.randn(5, 8), torch.randn(3, 8)
    h = layer.norm(x + layer.linear(attention_reference(layer.attention, x, m)))
    ref = layer.norm_out(h + layer.squeeze(torch.relu(layer.expand(h))))
    torch.testing.assert_close(layer(x, m), ref, rtol=1e-5, atol=1e-5)


def test_geometric_transformer_sequential_blocks(rng):
    torch.manual_seed(0)
    tr = GeometricTransformer(12, 10, 8, 2, ["self", "cross"], 0.2, 15.0, 3)
    rp = torch.from_numpy(rng.normal(size=(9, 3)).astype(np.float32))
    sp = torch.from_numpy(rng.normal(size=(6, 3)).astype(np.float32))
    rf, sf = torch.randn(9, 12), torch.randn(6, 12)
    out_r, out_s = tr(rp, sp, rf, sf)
    assert out_r.shape == (9, 10) and out_s.shape == (6, 10)
    # manual composition: self (shared weights) then sequential cross, ref first
    r, s = tr.in_proj(rf), tr.in_proj(sf)
    r = tr.layers[0](r, r, tr.embedding.provider(rp, True))
    s = tr.layers[0](s, s, tr.embedding.provider(sp, True))
    r = tr.layers[1](r, s)
    s = tr.layers[1](s, r)
    torch.testing.assert_close(out_r, tr.out_proj(r))
    torch.testing.assert_close(out_s, tr.out_proj(s))
    # large-cloud path: no cached (n, n, d) embedding, same result
    tr.cache_elements = 0
    with torch.no_grad():
        o2 = tr(rp, sp, rf, sf)
    torch.testing.assert_close(o2[0], out_r.detach(), rtol=1e-5, atol=1e-5)


def test_padded_embedding_equals_per_cloud_embeddings(rng):
    torch.manual_seed(0)
    gse = GeometricStructureEmbedding(16, 0.2, 15.0, 3).double()
    clouds = [torch.from_numpy(rng.normal(size=(n, 3))) for n in (6, 11, 4)]
    batch = gse.padded(clouds)
    assert batch.shape == (3, 11, 11, 16) and torch.isfinite(batch).all()
    for s, p in enumerate(clouds):
        n = p.shape[0]
        torch.testing.assert_close(batch[s, :n, :n], gse(p), rtol=1e-12, atol=1e-12)
    # pads never become angle neighbours, wherever a cloud lies (here around the pads' origin and
    # far from it)
    far = [clouds[0] + 1e6, clouds[1] * 0.01]
    batch = gse.padded(far)
    for s, p in enumerate(far):
        n = p.shape[0]
        torch.testing.assert_close(batch[s, :n, :n], gse(p), rtol=1e-12, atol=1e-12)
    # a cloud of k_a points or fewer has fewer angle neighbours: no batch
    assert gse.padded(clouds + [torch.zeros(3, 3, dtype=torch.float64)]) is None


@pytest.mark.parametrize(
    "ref_sizes, src_sizes, gpu_form",
    [
        ([5, 9, 2], [7, 3, 6], False),  # per-cloud embeddings (the CPU form)
        ([5, 9, 2], [7, 3, 6], True),  # GPU form, but clouds of <= k_a points: per cloud as well
        ([5, 9, 4], [7, 12, 6], True),
        ([9], [6], True),  # one pair: on a GPU its two clouds form the padded batch too
        ([9], [6], False),  # one pair on the CPU: the plain forward
    ],
)  # GPU form: one padded embedding pass
def test_forward_pairs_equals_per_pair_forward_and_gradients(
    assert_pairs_match_single, monkeypatch, ref_sizes, src_sizes, gpu_form
):
    """The padded batch of 2B clouds (sizes from 2 points, below k_a + 1, up to 12) gives every
    pair the same features and the weights the same gradients as B separate forwards (float64),
    in both device forms (``oaaformer/modules/device_strategy.py``)."""
    from oaaformer.modules import device_strategy

    if gpu_form:
        monkeypatch.setattr(device_strategy, "CACHE_FRIENDLY_DEVICES", set())
    torch.manual_seed(0)
    model = GeometricTransformer(
        8, 12, 16, 4, ["self", "cross", "self", "cross"], sigma_d=0.3, sigma_a=15.0, angle_k=3
    ).double()
    calls = []
    padded = model.embedding.padded
    monkeypatch.setattr(
        model.embedding, "padded", lambda clouds, *tables: calls.append(padded(clouds, *tables)) or calls[-1]
    )
    ref_pts = [torch.randn(n, 3, dtype=torch.float64) for n in ref_sizes]
    src_pts = [torch.randn(n, 3, dtype=torch.float64) for n in src_sizes]
    ref_f = [torch.randn(n, 8, dtype=torch.float64) for n in ref_sizes]
    src_f = [torch.randn(n, 8, dtype=torch.float64) for n in src_sizes]
    weights = [torch.randn(n, 12, dtype=torch.float64) for n in ref_sizes + src_sizes]
    assert_pairs_match_single(
        model,
        [model(*a) for a in zip(ref_pts, src_pts, ref_f, src_f)],
        model.forward_pairs(ref_pts, src_pts, ref_f, src_f),
        weights,
    )
    # which embedding form ran
    assert [c is not None for c in calls] == ([min(ref_sizes + src_sizes) > 3] if gpu_form else [])
    if not gpu_form and len(ref_sizes) == 1:
        assert not calls


def test_forward_pairs_checks_its_lists():
    model = GeometricTransformer(8, 12, 16, 4, ["self"], sigma_d=0.3, sigma_a=15.0, angle_k=3)
    with pytest.raises(ValueError, match="one entry per pair"):
        model.forward_pairs([torch.randn(3, 3)], [], [torch.randn(3, 8)], [torch.randn(3, 8)])


@pytest.mark.parametrize("reduction", ["max", "mean"])
def test_embedding_node_gradients_match_plain_autograd(rng, reduction):
    """The memory-lean embedding node (codes recomputed in the backward, max winners as bytes) gives
    the weights the gradients of the explicit formula run through plain autograd (float64)."""
    torch.manual_seed(0)
    gse = GeometricStructureEmbedding(16, 0.2, 15.0, 3, reduction_a=reduction).double()
    pts = torch.from_numpy(rng.normal(size=(12, 3)))
    weights = torch.from_numpy(rng.normal(size=(12, 12, 16)))
    rho, alpha = embedding_indices(pts, angle_knn(pts, 3), 0, 12, 0.2, 15.0)
    angle = gse.proj_a(sinusoidal_embedding(alpha, 16))
    explicit = gse.proj_d(sinusoidal_embedding(rho, 16)) + (
        angle.max(dim=2)[0] if reduction == "max" else angle.mean(dim=2)
    )
    want = torch.autograd.grad((explicit * weights).sum(), list(gse.parameters()))
    out = gse(pts)
    torch.testing.assert_close(out, explicit.detach(), rtol=1e-12, atol=1e-12)
    got = torch.autograd.grad((out * weights).sum(), list(gse.parameters()))
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=1e-10, atol=1e-10)


def test_embedding_node_under_bfloat16_autocast(rng):
    """Under CPU bf16 autocast the projections run in bf16 like the Linear layers around them; the
    weight gradients come back in the weights' float32 and stay close to the float32 ones."""
    torch.manual_seed(0)
    gse = GeometricStructureEmbedding(32, 0.2, 15.0, 3)
    pts = torch.from_numpy(rng.normal(size=(20, 3)).astype(np.float32))
    full = gse(pts)
    (full.square().mean()).backward()
    want = [p.grad.clone() for p in gse.parameters()]
    gse.zero_grad()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        half = gse(pts)
    assert half.dtype == torch.bfloat16
    (half.float().square().mean()).backward()
    for p, w in zip(gse.parameters(), want):
        assert p.grad.dtype == torch.float32
        assert float((p.grad - w).norm() / w.norm()) < 0.05
    torch.testing.assert_close(half.float(), full, rtol=0.05, atol=0.05)

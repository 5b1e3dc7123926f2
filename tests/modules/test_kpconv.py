"""KPConv backbone: kernel table, KPConv vs a float64 brute force, blocks, backbone."""

import math

import numpy as np
import pytest
import torch

from oaaformer.modules.kpconv import (
    KERNEL_POINTS_15,
    KPConv,
    KPConvFPN,
    ResidualBlock,
    kernel_points,
    maxpool,
    nearest_upsample,
    segment_group_norm,
)


def test_kernel_table_geometry():
    kp = np.asarray(KERNEL_POINTS_15)
    assert kp.shape == (15, 3)
    assert np.all(kp[0] == 0)
    radii = np.linalg.norm(kp[1:], axis=1)
    assert np.all(np.abs(radii - 0.66) < 0.01)
    # row-major reading: row 4 holds points 12, 13, 14 (GeoTransformer's k_015_center_3D.ply order)
    np.testing.assert_allclose(kp[12], [0.490547, 0.268807, 0.352192])
    np.testing.assert_allclose(kp[14], [0.034154, 0.658583, 0.045140])
    np.testing.assert_allclose(kernel_points(0.5).numpy(), 0.5 * kp, rtol=1e-6)
    with pytest.raises(ValueError):
        kernel_points(0.5, 12)


def kpconv_reference(s_feats, q_points, s_points, nbrs, kp, sigma, weights, bias):
    """Loop-wise float64 KPConv: shadow-row padding, offsets, linear influences, weighted sums,
    GeoTransformer's neighbour-count normalisation, bias."""
    s_feats, q_points, s_points = (np.asarray(x, np.float64) for x in (s_feats, q_points, s_points))
    kp, weights, bias = (np.asarray(x, np.float64) for x in (kp, weights, bias))
    ns = s_points.shape[0]
    out = np.zeros((q_points.shape[0], weights.shape[2]))
    for i in range(q_points.shape[0]):
        acc = np.zeros_like(out[i])
        count = 0
        for j in nbrs[i]:
            if j == ns:  # shadow row: point at 1e6 (zero influence), zero features (not counted)
                continue
            y = s_points[j] - q_points[i]
            f = s_feats[j]
            if f.sum() > 0:
                count += 1
            for k in range(kp.shape[0]):
                h = max(0.0, 1.0 - np.linalg.norm(y - kp[k]) / sigma)
                acc += h * (f @ weights[k])
        out[i] = acc / max(count, 1) + bias
    return out


def test_kpconv_matches_bruteforce(rng):
    ns, nq, h, cin, cout, radius, sigma = 40, 17, 9, 5, 7, 0.3, 0.25
    s_points = rng.uniform(-0.3, 0.3, (ns, 3)).astype(np.float32)
    q_points = s_points[:nq] + rng.normal(0, 0.02, (nq, 3)).astype(np.float32)
    s_feats = rng.normal(0, 1, (ns, cin)).astype(np.float32)
    s_feats[::4] = -np.abs(s_feats[::4])  # non-positive sums are not counted (reference quirk)
    nbrs = rng.integers(0, ns, (nq, h))
    nbrs[:, -3:] = ns  # padding
    conv = KPConv(cin, cout, 15, radius, sigma)
    with torch.no_grad():
        conv.bias.normal_()
    out = (
        conv(torch.from_numpy(s_feats), torch.from_numpy(q_points), torch.from_numpy(s_points), torch.from_numpy(nbrs))
        .detach()
        .numpy()
    )
    ref = kpconv_reference(
        s_feats,
        q_points,
        s_points,
        nbrs,
        conv.kernel_points.numpy(),
        sigma,
        conv.weights.detach().numpy(),
        conv.bias.detach().numpy(),
    )
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-5)
    # chunking over queries gives the same numbers
    conv.chunk_elements = 50
    out2 = (
        conv(torch.from_numpy(s_feats), torch.from_numpy(q_points), torch.from_numpy(s_points), torch.from_numpy(nbrs))
        .detach()
        .numpy()
    )
    np.testing.assert_allclose(out2, out, rtol=1e-6, atol=1e-6)


def test_kpconv_init_bounds():
    torch.manual_seed(0)
    conv = KPConv(32, 64, 15, 0.1, 0.1)
    bound = 1.0 / math.sqrt(32 * 64)
    w, b = conv.weights.detach(), conv.bias.detach()
    assert w.abs().max() <= bound and w.abs().max() > 0.9 * bound
    assert b.abs().max() <= bound and b.abs().max() > 0.5 * bound  # not zero (GeoTransformer's initialisation)


def test_segment_group_norm_equals_groupnorm_per_segment(rng):
    x = torch.from_numpy(rng.normal(2.0, 3.0, (50, 16)).astype(np.float32))
    seg = torch.from_numpy(np.array([0] * 20 + [1] * 12 + [0] * 8 + [1] * 10))
    gn = torch.nn.GroupNorm(4, 16)
    with torch.no_grad():
        gn.weight.normal_()
        gn.bias.normal_()
    out = segment_group_norm(x, 4, gn.weight, gn.bias, seg, 2)
    for s in (0, 1):
        m = seg == s
        ref = gn(x[m].t().unsqueeze(0)).squeeze(0).t()
        torch.testing.assert_close(out[m], ref, rtol=1e-5, atol=1e-5)
    # one segment: exactly GroupNorm over (1, C, N)
    torch.testing.assert_close(segment_group_norm(x, 4, gn.weight, gn.bias), gn(x.t().unsqueeze(0)).squeeze(0).t())


def test_maxpool_and_upsample(rng):
    feats = torch.from_numpy(rng.normal(0, 1, (6, 3)).astype(np.float32))
    idx = torch.tensor([[0, 1, 6], [5, 6, 6], [6, 6, 6]])
    pooled = maxpool(feats, idx, chunk_elements=3)
    f = feats.numpy()
    expect = np.stack([np.maximum(np.maximum(f[0], f[1]), 0), np.maximum(f[5], 0), np.zeros(3)])
    np.testing.assert_allclose(pooled.numpy(), expect)
    up = nearest_upsample(feats, torch.tensor([[2, 0], [6, 6]]))
    np.testing.assert_allclose(up.numpy(), np.stack([f[2], np.zeros(3)]))


def test_residual_block_strided_shapes():
    blk = ResidualBlock(16, 32, 15, 0.1, 0.1, 4, strided=True)
    assert blk.unary1 is not None and blk.unary_shortcut is not None
    s = torch.rand(30, 3)
    q = s[:10]
    nbr = torch.randint(0, 31, (10, 5))
    assert blk(torch.rand(30, 16), q, s, nbr).shape == (10, 32)
    same = ResidualBlock(32, 32, 15, 0.1, 0.1, 8)
    assert same.unary_shortcut is None and same.unary1 is not None  # mid = 8 != 32


@pytest.mark.parametrize(
    "stages,fine,init,out,expect",
    [
        (4, 2, 64, 256, [(1536, 512), (768, 256)]),  # 3DMatch
        (5, 2, 64, 256, [(3072, 1024), (1536, 512), (768, 256)]),  # KITTI
        (3, 1, 64, 256, [(768, 256), (384, 256)]),  # ModelNet
    ],
)
def test_backbone_layer_lists(stages, fine, init, out, expect):
    bb = KPConvFPN(stages, 1, init, out, 15, 0.0625, 0.05, 32, fine)
    dec = [(m.mlp.in_features, m.mlp.out_features) for m in bb.decoder]
    assert dec == expect
    assert bb.coarse_dim == init * 2**stages
    # encoder widths and radii: level l's strided block uses the previous level's radius
    first = bb.encoder[0]
    assert (first[0].kpconv.in_channels, first[0].kpconv.out_channels) == (1, init)
    for l in range(2, stages + 1):
        s, r1, r2 = bb.encoder[l - 1]
        assert s.strided and not r1.strided and not r2.strided
        assert s.kpconv.radius == pytest.approx(0.0625 * 2 ** (l - 2))
        assert r1.kpconv.radius == pytest.approx(0.0625 * 2 ** (l - 1))
        assert r2.unary2.mlp.out_features == init * 2**l


def _pyramid(clouds, cfg):
    from oaaformer.data import collate

    items = [{"ref_points": r, "src_points": s} for r, s in clouds]
    return collate(items, cfg)


def test_backbone_batch_independent(rng):
    """GroupNorm statistics are per pair: pair 0 of a 2-pair batch equals the pair alone.

    Neighbour limits are set (as calibrated limits are in practice) so that every list has the same
    width in both batches: the strided max-pool includes the zero shadow row exactly when a row is
    padded (the reference behaviour), so it depends on the stack's list width."""
    import oaaformer

    cfg = oaaformer.load_config("tiny", "backbone.neighbor_limits=[3, 6, 12]")
    clouds = [(rng.uniform(-1, 1, (300, 3)), rng.uniform(-1, 1, (280, 3))) for _ in range(2)]
    bb = KPConvFPN(3, 1, 16, 32, 15, cfg.backbone.init_radius, cfg.backbone.init_sigma, 8, 1)
    from oaaformer.models import OAAFormer

    b2, b1 = _pyramid(clouds, cfg), _pyramid(clouds[:1], cfg)

    bb.double()  # float64: the check is about which rows share statistics, not float32 rounding

    def run(batch, pairs):
        segs = [OAAFormer._segments(l, pairs) for l in batch["lengths"]]
        return bb(
            batch["features"].double(),
            [p.double() for p in batch["points"]],
            batch["neighbors"],
            batch["subsampling"],
            batch["upsampling"],
            segs,
            pairs,
        )

    for key in ("neighbors", "subsampling", "upsampling"):
        assert [t.shape[1] for t in b2[key]] == [t.shape[1] for t in b1[key]]
    c2, f2 = run(b2, 2)
    c1, f1 = run(b1, 1)
    assert c2.shape[1] == 128 and f2.shape[1] == 32
    lc, lf = b1["lengths"][2], b1["lengths"][0]
    lc2, lf2 = b2["lengths"][2], b2["lengths"][0]
    # [ref_1, ref_2, src_1, src_2]: compare ref_1 and src_1
    torch.testing.assert_close(c2[: lc[0]], c1[: lc[0]], rtol=1e-9, atol=1e-9)
    s0 = int(lc2[:2].sum())
    torch.testing.assert_close(c2[s0 : s0 + lc[1]], c1[lc[0] :], rtol=1e-9, atol=1e-9)
    s0 = int(lf2[:2].sum())
    torch.testing.assert_close(f2[s0 : s0 + lf[1]], f1[lf[0] :], rtol=1e-9, atol=1e-9)


def test_kpconv_chunk_budget_by_device(monkeypatch):
    """Without an explicit chunk_elements the torch path chunks by the device's budget: small on
    the CPU (memory), large where launches are the cost; both give the same numbers (float64)."""
    from oaaformer.modules import device_strategy
    from oaaformer.modules.kpconv import kpconv as kp

    torch.manual_seed(0)
    conv = KPConv(8, 5, 15, 0.3, 0.25).double()
    n, h = 400, 9
    s_points, q_points = torch.rand(n, 3, dtype=torch.float64), torch.rand(n, 3, dtype=torch.float64)
    feats = torch.rand(n, 8, dtype=torch.float64, requires_grad=True)  # grad: the torch path
    nbrs = torch.randint(0, n + 1, (n, h))
    per_query = h * (15 + 3) + 15 * 8
    chunks = []
    monkeypatch.setattr(kp.KPConv, "_chunk", lambda self, *a, _f=kp.KPConv._chunk: chunks.append(1) or _f(self, *a))
    monkeypatch.setattr(kp, "CHUNK_ELEMENTS", 100 * per_query)  # 4 chunks of 100 queries
    monkeypatch.setattr(kp, "FEWEST_OPS_CHUNK_ELEMENTS", 1000 * per_query)
    small = conv(feats, q_points, s_points, nbrs)
    assert len(chunks) == 4
    chunks.clear()
    monkeypatch.setattr(device_strategy, "CACHE_FRIENDLY_DEVICES", set())  # the CPU takes the GPU's form
    large = conv(feats, q_points, s_points, nbrs)
    assert len(chunks) == 1
    torch.testing.assert_close(large, small, rtol=1e-12, atol=1e-12)
    chunks.clear()
    conv.chunk_elements = 200 * per_query  # an explicit budget holds on every device
    conv(feats, q_points, s_points, nbrs)
    assert len(chunks) == 2

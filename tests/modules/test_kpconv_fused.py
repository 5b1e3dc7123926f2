"""The C++ CPU-inference paths of the backbone (``oaaformer._ext.kpconv_aggregate`` and
``neighbor_max``) against the torch formulation they replace (``KPConv._chunk``,
``blocks._maxpool_torch``), in float64 (values) and float32, through blocks and the whole FPN."""

import numpy as np
import pytest
import torch

from oaaformer.modules.kpconv import KPConv, KPConvFPN, maxpool
from oaaformer.modules.kpconv.blocks import _maxpool_torch
from oaaformer.ops import radius_neighbors


def neighbourhood(nq, ns, radius, limit, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    s_points = torch.rand(ns, 3, generator=g, dtype=dtype) * 4 * radius
    q_points = s_points[:nq] + 0.1 * radius * torch.randn(nq, 3, generator=g, dtype=dtype)
    nb = radius_neighbors(q_points.float(), s_points.float(), torch.tensor([nq]), torch.tensor([ns]), radius, limit)
    return q_points, s_points, nb


def torch_path(conv, *args):
    with torch.enable_grad():  # parameters require grad: the torch formulation runs
        return conv(*args).detach()


@pytest.mark.parametrize("c_in,c_out", [(1, 8), (7, 5), (32, 32)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_kpconv_fused_equals_torch_path(c_in, c_out, dtype):
    torch.manual_seed(0)
    conv = KPConv(c_in, c_out, 15, 0.3, 0.25).to(dtype)
    q, s, nb = neighbourhood(120, 300, 0.3, 25)
    q, s = q.to(dtype), s.to(dtype)
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(300, c_in, generator=g, dtype=dtype)
    feats[::3] = feats[::3].abs()  # some rows sum > 0 (counted), some not
    feats[5] = 0.0
    nb[3] = 300  # a query with no neighbour at all
    with torch.no_grad():
        assert conv._use_fused(feats)
        fused = conv(feats, q, s, nb)
    ref = torch_path(conv, feats, q, s, nb)
    assert fused.dtype == ref.dtype == dtype
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    assert (fused - ref).abs().max().item() <= tol * max(1.0, ref.abs().max().item())


def test_kpconv_fused_chunks_and_threads():
    """Query chunks and thread counts do not change the result."""
    torch.manual_seed(0)
    conv = KPConv(6, 4, 15, 0.3, 0.25, chunk_elements=15 * 6 * 7).double()  # chunks of 7 queries
    q, s, nb = neighbourhood(50, 200, 0.3, 20, seed=2)
    feats = torch.rand(200, 6, dtype=torch.float64)
    with torch.no_grad():
        a = conv(feats, q, s, nb)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            b = conv(feats, q, s, nb)
        finally:
            torch.set_num_threads(threads)
    assert torch.equal(a, b)
    assert (a - torch_path(conv, feats, q, s, nb)).abs().max().item() < 1e-12


def test_kpconv_fused_chunk_cap_keeps_the_result(monkeypatch):
    """The C++ path's own chunk cap (``FUSED_CHUNK_ELEMENTS``) bounds the chunks below the memory
    knob and leaves the values as they are."""
    import oaaformer.modules.kpconv.kpconv as kp

    torch.manual_seed(0)
    conv = KPConv(6, 4, 15, 0.3, 0.25).double()
    q, s, nb = neighbourhood(50, 200, 0.3, 20, seed=3)
    feats = torch.rand(200, 6, dtype=torch.float64)
    calls = []
    real = kp.torch.mm

    def counting_mm(*args, **kwargs):
        calls.append(args[0].shape[0])
        return real(*args, **kwargs)

    with torch.no_grad():
        whole = conv(feats, q, s, nb)
        monkeypatch.setattr(kp, "FUSED_CHUNK_ELEMENTS", 15 * 6 * 8)  # chunks of 8 queries
        monkeypatch.setattr(kp.torch, "mm", counting_mm)
        capped = conv(feats, q, s, nb)
    monkeypatch.undo()
    assert calls == [8] * 6 + [2]
    assert (capped - whole).abs().max().item() < 1e-12
    assert (capped - torch_path(conv, feats, q, s, nb)).abs().max().item() < 1e-12


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_kpconv_aggregate_influence_at_the_edge_of_reach(dtype):
    """Neighbours just inside sigma of a kernel point contribute their tiny influence
    ``1 - |y - x_k| / sigma``; those at or beyond sigma contribute nothing (hand-computed)."""
    from oaaformer.ops._ext_loader import ext

    fn = ext().kpconv_aggregate if dtype == np.float32 else ext().kpconv_aggregate_f64
    sigma = 0.05
    eps = 1e-5 if dtype == np.float32 else 1e-9
    dist = np.array([sigma * (1 - eps), sigma, sigma * (1 + eps)])
    s = np.zeros((3, 3), dtype)
    s[:, 0] = dist
    feats = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]], dtype)
    q = np.zeros((1, 3), dtype)
    kp = np.zeros((2, 3), dtype)
    kp[1] = [10.0, 0.0, 0.0]  # out of everyone's reach
    agg, count = fn(q, s, feats, feats.sum(1), np.arange(3, dtype=np.int64)[None], kp, sigma, 1)
    w = np.maximum(0.0, 1.0 - s[:, 0].astype(np.float64) / sigma)
    assert w[0] > 0 and w[1] == w[2] == 0.0
    expect = (w[:, None] * feats.astype(np.float64)).sum(0)
    agg = agg.reshape(2, 2)
    np.testing.assert_allclose(agg[0], expect, rtol=0.05 if dtype == np.float32 else 1e-6)
    assert np.all(agg[0] > 0) and np.all(agg[1] == 0) and count[0] == 3


def test_kpconv_fused_rejects_bad_neighbours():
    conv = KPConv(2, 2, 15, 0.3, 0.25)
    q, s, nb = neighbourhood(10, 30, 0.3, 8)
    nb[0, 0] = 31
    with torch.no_grad(), pytest.raises(ValueError, match="neighbour index 31"):
        conv(torch.ones(30, 2), q.float(), s.float(), nb)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_maxpool_fused_equals_torch_bitwise(dtype):
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(200, 24, generator=g, dtype=dtype)
    nb = torch.randint(0, 201, (150, 18), generator=g)
    nb[0] = 200  # pads only: zeros
    nb[1, :4] = 7  # duplicates
    nb[2] = torch.arange(18)  # no pad: the zero row does not take part
    with torch.no_grad():
        fused = maxpool(feats, nb)
    assert torch.equal(fused, _maxpool_torch(feats, nb))
    feats[3, 2] = float("nan")
    nb[4, 5] = 3
    with torch.no_grad():
        fused = maxpool(feats, nb)
    assert torch.isnan(fused[4, 2])
    assert torch.allclose(fused, _maxpool_torch(feats, nb), rtol=0, atol=0, equal_nan=True)


def test_backbone_inference_equals_training_formulation():
    """The whole FPN (eval mode) under no_grad (C++ paths) vs with gradients (torch paths), float64."""
    from oaaformer.config import load_config
    from oaaformer.data import collate

    cfg = load_config("3dmatch")
    g = torch.Generator().manual_seed(0)
    pts = [(torch.rand(900, 3, generator=g) * 0.8).numpy() for _ in range(2)]
    batch = collate([{"src_points": pts[0], "ref_points": pts[1]}], cfg)
    torch.manual_seed(0)
    bb = cfg.backbone
    fpn = (
        KPConvFPN(
            bb.num_stages,
            bb.input_dim,
            bb.init_dim,
            bb.output_dim,
            bb.kernel_size,
            bb.init_radius,
            bb.init_sigma,
            bb.group_norm,
            cfg.fine.fine_level,
        )
        .double()
        .eval()
    )
    args = (
        batch["features"].double(),
        [p.double() for p in batch["points"]],
        batch["neighbors"],
        batch["subsampling"],
        batch["upsampling"],
    )
    with torch.no_grad():
        fast = fpn(*args)
    with torch.enable_grad():
        ref = [t.detach() for t in fpn(*args)]
    for a, b in zip(fast, ref):
        assert (a - b).abs().max().item() < 1e-10 * max(1.0, b.abs().max().item())

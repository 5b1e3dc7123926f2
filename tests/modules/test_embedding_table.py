"""Interpolated geometric structure embedding (``cfg.coarse.embedding_table``) against the
exact path in float64: values within the stated bound, gradients of all four projection
parameters, the custom backward against autograd of the same interpolation, mode selection."""

import math

import pytest
import torch

from oaaformer.modules.geotransformer import GeometricStructureEmbedding, GeometricTransformer
from oaaformer.modules.geotransformer.embedding import (
    EmbeddingTables,
    _frequencies,
    angle_knn,
    embedding_indices,
    table_step,
)


def gse(reduction="max", tol=1e-5, d=64, seed=0):
    torch.manual_seed(seed)
    m = GeometricStructureEmbedding(d, 0.2, 15.0, 3, reduction, table="always", table_tol=tol).double()
    with torch.no_grad():  # larger than the default init: a harder curve to interpolate
        for p in m.parameters():
            p.mul_(4.0)
    return m


def cloud(n, extent, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g, dtype=torch.float64) * extent


def exact_and_table(m, pts, tables=None):
    exact = m.provider(pts, True, tables=None).full()
    tables = tables or m.tables_for([pts])
    assert tables is not None
    return exact, m.provider(pts, True, tables=tables).full()


@pytest.mark.parametrize("reduction", ["max", "mean"])
@pytest.mark.parametrize("tol", [1e-4, 1e-6])
def test_table_values_within_stated_bound(reduction, tol):
    """|r_table - r_exact| <= 2 tol per entry (one tol per term), float64."""
    m = gse(reduction, tol)
    pts = cloud(50, 2.0)
    exact, approx = exact_and_table(m, pts)
    err = (approx - exact).abs().max().item()
    assert err <= 2 * tol
    assert err > 1e-3 * tol  # the table path really interpolates (not the exact one by accident)


def test_step_bound_is_tight_for_one_sinusoid():
    """The step formula's bound: one channel a sin(w u) has |f''| = a w^2 exactly."""
    w = torch.zeros(1, 4, dtype=torch.float64)
    w[0, 2] = 3.0  # sin(u * w_1), w_1 = 10000^(-2/4) = 0.01
    freq = _frequencies(4, "cpu", torch.float64)
    h = table_step(w, 1e-6)
    assert h == pytest.approx(math.sqrt(8e-6 / (3.0 * freq[1].item() ** 2)))


def test_table_float32_matches_float64_exact():
    """The default float32 inference path against float64 exact: within 2 tol + float32 rounding."""
    m = gse("max", 1e-5)
    pts = cloud(80, 3.0)
    exact = m.provider(pts, True, tables=None).full()
    m32 = m.float()
    with torch.inference_mode():
        approx = m32.provider(pts.float(), True, tables=m32.tables_for([pts.float()])).full()
    assert approx.dtype == torch.float32
    assert (approx.double() - exact).abs().max().item() <= 2e-5 + 1e-5


def grads(m, pts, use_tables, seed=3):
    m.zero_grad()
    with torch.enable_grad():
        tables = m.tables_for([pts]) if use_tables else None
        assert (tables is not None) == use_tables
        out = m.provider(pts, True, tables=tables).full()
        g = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed), dtype=out.dtype)
        (out * g).sum().backward()
    return [p.grad.clone() for p in m.parameters()]


@pytest.mark.parametrize("reduction", ["max", "mean"])
def test_table_gradients_match_exact(reduction):
    """Gradients reach W_D, b_D, W_A, b_A through the tables and match the exact path's (float64;
    a tight tol so that no max winner flips between the two paths)."""
    m = gse(reduction, 1e-9)
    m.table_max_size = 1 << 20
    pts = cloud(20, 0.5)
    exact, table = grads(m, pts, False), grads(m, pts, True)
    for (name, _), a, b in zip(m.named_parameters(), exact, table):
        assert (a - b).abs().max().item() <= 1e-6 * a.abs().max().item(), name


@pytest.mark.parametrize("reduction", ["max", "mean"])
def test_table_backward_equals_autograd_of_the_interpolation(reduction):
    """The custom node's backward against plain autograd ops computing the same interpolation
    (coarse tables, so the interpolation differs visibly from the exact curve)."""
    m = gse(reduction, 1e-2)
    pts = cloud(30, 2.0)
    knn = angle_knn(pts, 3)
    rho, alpha = embedding_indices(pts, knn, 0, 30, m.sigma_d, m.sigma_a)

    def plain(tables):
        def interp(t, u, inv):
            x = (u * inv).clamp(0, t.shape[0] - 1)
            left = x.floor().long().clamp(max=t.shape[0] - 2)
            f = (x - left).unsqueeze(-1)
            return t[left] * (1 - f) + t[left + 1] * f

        angle = interp(tables.t_a, alpha, tables.inv_a)
        angle = angle.amax(-2) if reduction == "max" else angle.mean(-2)
        return interp(tables.t_d, rho, tables.inv_d) + angle

    g = torch.randn(30, 30, m.hidden_dim, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    results = []
    for fn in (lambda t: m.embed(rho, alpha, t), plain):
        m.zero_grad()
        with torch.enable_grad():
            tables = m.tables_for([pts])
            out = fn(tables)
            (out * g).sum().backward()
        results.append((out.detach(), [p.grad.clone() for p in m.parameters()]))
    (out_a, g_a), (out_b, g_b) = results
    assert torch.allclose(out_a, out_b, rtol=0, atol=1e-12)
    for a, b in zip(g_a, g_b):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-10)


def test_mode_selection():
    m = gse("max", 1e-5)
    pts = cloud(10, 1.0)
    m.table = "inference"
    with torch.enable_grad():
        assert m.tables_for([pts]) is None  # training: exact
    with torch.no_grad():
        assert isinstance(m.tables_for([pts]), EmbeddingTables)
    with torch.no_grad():  # inference on another device: exact
        assert m.tables_for([pts.to("meta")]) is None
    m.table = "off"
    with torch.no_grad():
        assert m.tables_for([pts]) is None
    m.table = "always"
    with torch.enable_grad():
        assert m.tables_for([pts]) is not None
    m.table_max_size = 8  # a grid above the cap: exact path
    assert m.tables_for([pts]) is None
    with pytest.raises(ValueError, match="table must be"):
        GeometricStructureEmbedding(16, 0.2, 15.0, 3, table="sometimes")
    with pytest.raises(ValueError, match="table_tol"):
        GeometricStructureEmbedding(16, 0.2, 15.0, 3, table_tol=0.0)


def test_tables_cover_both_clouds_and_blocks():
    """One pair of tables for two clouds (the larger extent), row blocks equal the full embedding."""
    m = gse("max", 1e-6)
    small, large = cloud(12, 0.3, seed=2), cloud(40, 4.0, seed=3)
    tables = m.tables_for([small, large])
    for pts in (small, large):
        exact, approx = exact_and_table(m, pts, tables)
        assert (approx - exact).abs().max().item() <= 2e-6
        prov = m.provider(pts, False, tables=tables)
        blocks = torch.cat([prov.rows(s, min(s + 7, pts.shape[0])) for s in range(0, pts.shape[0], 7)])
        assert torch.equal(blocks, approx)


def test_transformer_inference_table_vs_exact():
    """The geometric transformer under no_grad: the default (tables) against ``off``, float64."""
    torch.manual_seed(0)
    tr = GeometricTransformer(
        8, 16, 32, 4, ["self", "cross", "self", "cross"], sigma_d=0.2, sigma_a=15.0, angle_k=3
    ).double()
    ref, src = cloud(25, 2.0, seed=4), cloud(30, 2.0, seed=5)
    rf, sf = torch.randn(25, 8, dtype=torch.float64), torch.randn(30, 8, dtype=torch.float64)
    with torch.no_grad():
        assert tr.embedding.tables_for([ref, src]) is not None
        a = tr(ref, src, rf, sf)
        tr.embedding.table = "off"
        b = tr(ref, src, rf, sf)
    for x, y in zip(a, b):
        assert (x - y).abs().max().item() < 1e-4


@pytest.mark.parametrize("reduction", ["max", "mean"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_cpp_lookup_equals_torch_lookup(reduction, dtype):
    """CPU inference's C++ lookup (``_ext.embedding_table_lookup``) against the torch chunks
    (``_TableLookup._run``, which training uses), including values clamped at the grid ends."""
    from oaaformer.modules.geotransformer.embedding import _lookup_op, _TableLookup

    assert _lookup_op() is not None
    m = gse(reduction, 1e-4).to(dtype)
    pts = cloud(40, 2.0).to(dtype)
    tables = m.tables_for([pts])
    knn = angle_knn(pts, 3)
    rho, alpha = embedding_indices(pts, knn, 0, 40, m.sigma_d, m.sigma_a)
    rho, alpha = rho.reshape(-1).clone(), alpha.reshape(-1, 3).clone()
    rho[0], alpha[1, 2] = 1e9, -1.0  # beyond the grid: clamped, as in the torch path
    with torch.no_grad():
        fast = m.embed(rho, alpha, tables)
    ref = torch.empty_like(fast)
    _TableLookup._run(
        ref, None, rho, alpha, tables.t_d.detach(), tables.t_a.detach(), tables.inv_d, tables.inv_a, reduction
    )
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    assert (fast - ref).abs().max().item() <= tol
    op = _lookup_op()[0 if dtype == torch.float32 else 1]
    none = op(
        rho.numpy(),
        alpha[:, :0].contiguous().numpy(),
        tables.t_d.detach().numpy(),
        tables.t_a.detach().numpy(),
        tables.inv_d,
        tables.inv_a,
        0,
        1,
    )
    ref0 = torch.empty_like(fast)
    _TableLookup._run(
        ref0, None, rho, alpha[:, :0], tables.t_d.detach(), tables.t_a.detach(), tables.inv_d, tables.inv_a, reduction
    )
    assert (torch.from_numpy(none) - ref0).abs().max().item() <= tol


def test_cpp_lookup_writes_into_out_and_refuses_a_wrong_buffer():
    """``out=``: the result lands in the given array (the same memory, the same values as a fresh
    result); a buffer of another dtype, shape or layout is refused, never silently copied."""
    import numpy as np

    from oaaformer.modules.geotransformer.embedding import _lookup_op

    m = gse("max", 1e-4).float()
    pts = cloud(30, 2.0).float()
    tables = m.tables_for([pts])
    rho, alpha = embedding_indices(pts, angle_knn(pts, 3), 0, 30, m.sigma_d, m.sigma_a)
    args = (
        rho.reshape(-1).numpy(),
        alpha.reshape(-1, 3).contiguous().numpy(),
        tables.t_d.detach().numpy(),
        tables.t_a.detach().numpy(),
        tables.inv_d,
        tables.inv_a,
        0,
        1,
    )
    op = _lookup_op()[0]
    fresh = op(*args)
    buf = np.full(fresh.shape, np.nan, np.float32)
    got = op(*args, out=buf)
    assert np.shares_memory(got, buf)
    assert np.array_equal(buf, fresh)
    n, d = fresh.shape
    for bad in (
        np.empty((n, d), np.float64),
        np.empty((n, d + 1), np.float32),
        np.empty((d, n), np.float32).T,
        np.empty((n, d), np.float32)[:, ::-1],
    ):
        with pytest.raises(ValueError, match="out must be a writeable C-contiguous"):
            op(*args, out=bad)
    ro = np.empty((n, d), np.float32)
    ro.flags.writeable = False
    with pytest.raises(ValueError, match="out must be"):
        op(*args, out=ro)


def test_transformer_reuses_embedding_buffers_between_forwards():
    """CPU inference writes each cloud's interpolated embedding into a kept buffer: the same
    memory on the next forward, the same outputs as fresh tensors; nothing kept in training,
    above the limit, or in a copy of the module."""
    import copy
    import pickle

    torch.manual_seed(0)
    blocks = ["self", "cross", "self", "cross"]
    tr = GeometricTransformer(8, 16, 32, 4, blocks, sigma_d=0.2, sigma_a=15.0, angle_k=3, scratch_elements=1 << 20)
    fresh = copy.deepcopy(tr)
    fresh.scratch.max_elements = 0
    ref, src = cloud(25, 2.0, seed=4).float(), cloud(30, 2.0, seed=5).float()
    rf, sf = torch.randn(25, 8), torch.randn(30, 8)
    with torch.no_grad():
        a = tr(ref, src, rf, sf)
        held = tr.scratch.nbytes()
        assert held == (25 * 25 + 30 * 30) * 32 * 4
        ptrs = {k: v.data_ptr() for k, v in tr.scratch._store().items()}
        b = tr(ref, src, rf, sf)
        assert {k: v.data_ptr() for k, v in tr.scratch._store().items()} == ptrs
        c = fresh(ref, src, rf, sf)
        assert fresh.scratch.nbytes() == 0
    for x, y, z in zip(a, b, c):
        assert torch.equal(x, y) and torch.equal(x, z)
    assert copy.deepcopy(tr).scratch.nbytes() == 0
    assert pickle.loads(pickle.dumps(tr)).scratch.nbytes() == 0
    tr.scratch.clear()
    out = tr(ref, src, rf, sf)  # training: the exact path, no buffer
    assert tr.scratch.nbytes() == 0 and out[0].requires_grad
    tr.scratch.max_elements = 25 * 25 * 32  # the larger cloud no longer fits
    with torch.no_grad():
        tr(ref, src, rf, sf)
    assert tr.scratch.nbytes() == 25 * 25 * 32 * 4


def test_scratch_buffers_contract():
    from oaaformer.modules.scratch import ScratchBuffers

    s = ScratchBuffers(100)
    a = s.get("x", (4, 5), torch.float32)
    assert a.shape == (4, 5) and a.is_contiguous()
    assert s.get("x", (2, 5), torch.float32).data_ptr() == a.data_ptr()  # smaller: the same memory
    assert s.get("x", (10, 10), torch.float32).numel() == 100  # grown
    assert s.get("x", (101,), torch.float32) is None  # above the limit
    assert s.get("x", (3,), torch.float64).dtype == torch.float64
    assert s.get("x", (0, 3), torch.float32) is None
    for bad in (-1, 1.5, True, None):
        with pytest.raises(ValueError, match="max_elements must be an int >= 0"):
            ScratchBuffers(bad)


def test_scratch_limit_comes_from_the_config_and_is_validated():
    from oaaformer.config import load_config
    from oaaformer.models import build_model

    cfg = load_config("tiny", "coarse.embedding_scratch_elements=1234")
    assert build_model(cfg).transformer.scratch.max_elements == 1234
    with pytest.raises(ValueError, match="coarse.embedding_scratch_elements must be"):
        load_config("tiny", "coarse.embedding_scratch_elements=-1")

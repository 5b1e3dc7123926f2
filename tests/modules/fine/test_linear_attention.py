"""Linear attention (paper Eq. 7, with and without RoPE) equals explicit attention with the same kernel."""

import numpy as np
import pytest
import torch

from oaaformer.modules.fine.linear_attention import MultiHeadLinearAttention, elu_feature_map, linear_attention
from oaaformer.modules.fine.rope import rope_cos_sin


def _phi(x):
    return np.where(x > 0, x + 1.0, np.exp(x))  # elu(x) + 1


def _rot(x, cos, sin):
    """Numpy pair rotation; x (N, H, D), cos/sin (N, P)."""
    y = x.copy()
    P = cos.shape[1]
    for p in range(P):
        c, s = cos[:, p, None], sin[:, p, None]
        x0, x1 = x[:, :, 2 * p], x[:, :, 2 * p + 1]
        y[:, :, 2 * p] = x0 * c - x1 * s
        y[:, :, 2 * p + 1] = x0 * s + x1 * c
    return y


def _explicit(q, k, v, q_rope=None, k_rope=None, eps=1e-6):
    """Explicit O(L S) attention with weights phi(q).phi(k) / (sum_j phi(q).phi(k) + eps)."""
    pq, pk = _phi(q), _phi(k)
    den = np.einsum("lhd,shd->hls", pq, pk).sum(-1) + eps  # (H, L), un-rotated
    if q_rope is not None:
        pq, pk = _rot(pq, *q_rope), _rot(pk, *k_rope)
    A = np.einsum("lhd,shd->hls", pq, pk) / den[..., None]
    return np.einsum("hls,shv->lhv", A, v)


def test_feature_map():
    x = torch.tensor([-2.0, -0.5, 0.0, 0.5, 3.0], dtype=torch.float64)
    np.testing.assert_allclose(elu_feature_map(x).numpy(), _phi(x.numpy()), rtol=1e-15)
    assert (elu_feature_map(torch.randn(1000)) > 0).all()


@pytest.mark.parametrize("L,S,H,D,Dv", [(7, 11, 2, 8, 8), (1, 1, 1, 4, 3), (13, 5, 4, 16, 16)])
def test_equals_explicit_kernel_attention(rng, L, S, H, D, Dv):
    q, k, v = rng.normal(size=(L, H, D)), rng.normal(size=(S, H, D)), rng.normal(size=(S, H, Dv))
    out = linear_attention(*(torch.from_numpy(a) for a in (q, k, v)))
    assert out.dtype == torch.float64 and out.shape == (L, H, Dv)
    np.testing.assert_allclose(out.numpy(), _explicit(q, k, v), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("D", [16, 64, 14])
def test_equals_explicit_with_rope_in_numerator(rng, D):
    L, S, H = 9, 12, 2
    q, k, v = rng.normal(size=(L, H, D)), rng.normal(size=(S, H, D)), rng.normal(size=(S, H, D))
    qp, kp = rng.uniform(0, 1, size=(L, 3)), rng.uniform(0, 1, size=(S, 3))
    qr = rope_cos_sin(torch.from_numpy(qp), D, 0.1, origin=torch.zeros(3, dtype=torch.float64))
    kr = rope_cos_sin(torch.from_numpy(kp), D, 0.1, origin=torch.zeros(3, dtype=torch.float64))
    out = linear_attention(*(torch.from_numpy(a) for a in (q, k, v)), q_rope=qr, k_rope=kr)
    ref = _explicit(q, k, v, tuple(t.numpy() for t in qr), tuple(t.numpy() for t in kr))
    np.testing.assert_allclose(out.numpy(), ref, rtol=1e-10, atol=1e-12)
    # The rotation really enters: without it the result differs.
    assert not np.allclose(ref, _explicit(q, k, v))


def test_batch_dims_and_float32_stability(rng):
    q = torch.from_numpy(rng.normal(size=(3, 5, 2, 8)) * 4).float()
    k = torch.from_numpy(rng.normal(size=(3, 20000, 2, 8)) * 4).float()
    v = torch.from_numpy(rng.normal(size=(3, 20000, 2, 8)) * 100).float()
    out = linear_attention(q, k, v)
    assert out.shape == (3, 5, 2, 8) and torch.isfinite(out).all()
    ref = linear_attention(q.double(), k.double(), v.double())
    torch.testing.assert_close(out.double(), ref, rtol=1e-4, atol=1e-3)
    for b in range(3):  # each batch entry is independent
        torch.testing.assert_close(linear_attention(q[b], k[b], v[b]), out[b])


def test_low_precision_and_empty_keys(rng):
    q = torch.from_numpy(rng.normal(size=(6, 2, 8))).float()
    k = torch.from_numpy(rng.normal(size=(9, 2, 8))).float()
    v = torch.from_numpy(rng.normal(size=(9, 2, 8))).float()
    out16 = linear_attention(q.bfloat16(), k.bfloat16(), v.bfloat16())
    assert out16.dtype == torch.bfloat16
    torch.testing.assert_close(out16.float(), linear_attention(q, k, v), rtol=3e-2, atol=3e-2)
    empty = linear_attention(q, k[:0], v[:0])
    assert empty.shape == (6, 2, 8) and torch.all(empty == 0)
    with pytest.raises(ValueError, match="q_rope and k_rope"):
        linear_attention(q, k, v, q_rope=rope_cos_sin(torch.rand(6, 3), 8, 0.1))


def test_multihead_module_matches_manual_projection(rng):
    torch.manual_seed(0)
    att = MultiHeadLinearAttention(d_model=12, num_heads=3).double()
    assert all(mod.bias is None for mod in (att.q_proj, att.k_proj, att.v_proj, att.merge))
    x = torch.from_numpy(rng.normal(size=(5, 12)))
    m = torch.from_numpy(rng.normal(size=(8, 12)))
    pe_x = torch.from_numpy(rng.normal(size=(5, 12)))
    pe_m = torch.from_numpy(rng.normal(size=(8, 12)))
    out = att(x, m, x_pe=pe_x, m_pe=pe_m).detach().numpy()
    Wq, Wk, Wv, Wm = (
        p.detach().numpy() for p in (att.q_proj.weight, att.k_proj.weight, att.v_proj.weight, att.merge.weight)
    )
    q = ((x.numpy() + pe_x.numpy()) @ Wq.T).reshape(5, 3, 4)
    k = ((m.numpy() + pe_m.numpy()) @ Wk.T).reshape(8, 3, 4)
    v = (m.numpy() @ Wv.T).reshape(8, 3, 4)  # values carry no position code
    ref = _explicit(q, k, v).reshape(5, 12) @ Wm.T
    np.testing.assert_allclose(out, ref, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="divisible"):
        MultiHeadLinearAttention(10, 3)

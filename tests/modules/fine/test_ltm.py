"""The fine linear transformer (paper Section 3.3): shapes, gradients, position codes, block order."""

import math

import pytest
import torch

from oaaformer.config import load_config
from oaaformer.modules.fine.ltm import LinearTransformer, fine_pe_scale


def _inputs(m=37, n=29, d=32, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(m, d, generator=g, dtype=dtype),
        torch.randn(n, d, generator=g, dtype=dtype),
        torch.rand(m, 3, generator=g, dtype=dtype) * 0.5,
        torch.rand(n, 3, generator=g, dtype=dtype) * 0.5,
    )


def _twin(pe, other_pe, **kw):
    """Two LTMs with identical weights, differing only in the position code."""
    torch.manual_seed(3)
    a = LinearTransformer(d=32, num_heads=2, pe=pe, pe_scale=0.05, **kw)
    b = LinearTransformer(d=32, num_heads=2, pe=other_pe, pe_scale=0.05, **kw)
    b.load_state_dict(a.state_dict())
    return a, b


def test_shapes_dtype_and_defaults():
    ltm = LinearTransformer()
    assert ltm.d == 256 and ltm.num_heads == 4 and ltm.blocks == ["self", "cross"] * 3
    assert ltm.pe == "rope" and not ltm.rope_in_cross and len(ltm.layers) == 6
    for name, _ in ltm.named_parameters():
        assert "bias" not in name or "norm" in name, name  # only the LayerNorms have biases
    ref, src, rp, sp = _inputs(d=256)
    r, s = ltm(ref, src, rp, sp)
    assert r.shape == (37, 256) and s.shape == (29, 256) and r.dtype == torch.float32
    r64, s64 = ltm.double()(*(t.double() for t in (ref, src, rp, sp)))
    assert r64.dtype == torch.float64


def test_xavier_uniform_init():
    torch.manual_seed(0)
    ltm = LinearTransformer(d=64, num_heads=4, blocks=["self"])
    w = ltm.layers[0].attention.q_proj.weight
    bound = math.sqrt(6.0 / (64 + 64))
    assert w.abs().max() <= bound and w.abs().max() > 0.9 * bound
    w2 = ltm.layers[0].mlp[0].weight  # (128, 128)
    assert w2.abs().max() <= math.sqrt(6.0 / 256)


@pytest.mark.parametrize("pe", ["rope", "absolute", "none"])
def test_gradients_reach_every_parameter(pe):
    torch.manual_seed(1)
    ltm = LinearTransformer(d=32, num_heads=2, pe=pe, pe_scale=0.05)
    ref, src, rp, sp = _inputs()
    ref.requires_grad_(True)
    src.requires_grad_(True)
    r, s = ltm(ref, src, rp, sp)
    (r.pow(2).sum() + s.sin().sum()).backward()
    for name, p in ltm.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name
    assert ref.grad.abs().sum() > 0 and src.grad.abs().sum() > 0


def test_position_codes_change_the_output():
    ref, src, rp, sp = _inputs()
    a, b = _twin("rope", "none")
    ra, sa = a(ref, src, rp, sp)
    rb, sb = b(ref, src, rp, sp)
    assert (ra - rb).abs().max() > 1e-3 and (sa - sb).abs().max() > 1e-3
    c, _ = _twin("absolute", "none")
    rc, _ = c(ref, src, rp, sp)
    assert (rc - rb).abs().max() > 1e-3 and (rc - ra).abs().max() > 1e-3
    # pe="none" ignores the coordinates entirely.
    rn, sn = b(ref, src, rp * 7 + 1, sp - 3)
    torch.testing.assert_close(rn, rb)
    torch.testing.assert_close(sn, sb)


@pytest.mark.parametrize("rope_in_cross", [False, True])
def test_rope_ltm_translation_invariant(rope_in_cross):
    ltm, _ = _twin("rope", "none", rope_in_cross=rope_in_cross)
    ltm = ltm.double()
    ref, src, rp, sp = _inputs(dtype=torch.float64)
    r0, s0 = ltm(ref, src, rp, sp)
    t = torch.tensor([5.0, -12.0, 0.75], dtype=torch.float64)
    r1, s1 = ltm(ref, src, rp + t, sp + t)
    torch.testing.assert_close(r1, r0, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(s1, s0, rtol=1e-9, atol=1e-9)
    # Self layers see only relative positions within each cloud: moving one cloud alone changes
    # nothing unless RoPE also acts in the cross layers.
    r2, s2 = ltm(ref, src, rp, sp + t)
    if rope_in_cross:
        assert (r2 - r0).abs().max() > 1e-3
    else:
        torch.testing.assert_close(r2, r0, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(s2, s0, rtol=1e-9, atol=1e-9)
    # A rotation of both clouds changes the result (RoPE is not rotation invariant).
    c, s_ = math.cos(0.9), math.sin(0.9)
    R = torch.tensor([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    r3, _ = ltm(ref, src, rp @ R.T, sp @ R.T)
    assert (r3 - r0).abs().max() > 1e-3


def test_absolute_pe_is_not_translation_invariant():
    ltm, _ = _twin("absolute", "none")
    ref, src, rp, sp = _inputs()
    r0, _ = ltm(ref, src, rp, sp)
    # The per-pair min corner is subtracted, so shifting one cloud relative to the other matters.
    r1, _ = ltm(ref, src, rp + 0.37, sp)
    assert (r1 - r0).abs().max() > 1e-3


def _manual_layer(layer, x, m):
    """One LTM layer written out for pe='none' (independent of the module's forward)."""
    att = layer.attention
    h, dh = att.num_heads, att.head_dim
    q = (x @ att.q_proj.weight.T).view(-1, h, dh)
    k = (m @ att.k_proj.weight.T).view(-1, h, dh)
    v = (m @ att.v_proj.weight.T).view(-1, h, dh)
    pq, pk = torch.nn.functional.elu(q) + 1, torch.nn.functional.elu(k) + 1
    A = torch.einsum("lhd,shd->hls", pq, pk)
    A = A / (A.sum(-1, keepdim=True) + 1e-6)
    out = torch.einsum("hls,shd->lhd", A, v).reshape(x.shape[0], -1) @ att.merge.weight.T
    msg = torch.nn.functional.layer_norm(out, (x.shape[1],), layer.norm1.weight, layer.norm1.bias)
    hid = torch.relu(torch.cat([x, msg], 1) @ layer.mlp[0].weight.T) @ layer.mlp[2].weight.T
    msg = torch.nn.functional.layer_norm(hid, (x.shape[1],), layer.norm2.weight, layer.norm2.bias)
    return x + msg


def test_blocks_sequential_ref_first_against_manual():
    torch.manual_seed(5)
    ltm = LinearTransformer(d=16, num_heads=2, blocks=["self", "cross", "cross"], pe="none").double()
    for p in ltm.parameters():  # non-trivial LayerNorm affine too
        torch.nn.init.normal_(p, std=0.5)
    ref, src, rp, sp = _inputs(m=9, n=6, d=16, dtype=torch.float64)
    r, s = ref, src
    L0, L1, L2 = ltm.layers
    r, s = _manual_layer(L0, r, r), _manual_layer(L0, s, s)
    r = _manual_layer(L1, r, s)
    s = _manual_layer(L1, s, r)  # uses the updated ref
    r = _manual_layer(L2, r, s)
    s = _manual_layer(L2, s, r)
    out_r, out_s = ltm(ref, src, rp, sp)
    torch.testing.assert_close(out_r, r, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(out_s, s, rtol=1e-10, atol=1e-10)


def test_from_config_and_validation():
    cfg = load_config("tiny")
    ltm = LinearTransformer.from_config(cfg)
    assert ltm.d == cfg.fine.hidden_dim and ltm.blocks == cfg.fine.blocks
    assert ltm.pe == cfg.model.position_embedding
    assert fine_pe_scale(load_config("3dmatch")) == pytest.approx(0.05)
    assert fine_pe_scale(load_config("kitti")) == pytest.approx(0.6)
    assert fine_pe_scale(load_config("modelnet")) == pytest.approx(0.05)
    assert fine_pe_scale(load_config("3dmatch", "fine.pe_scale=0.2")) == pytest.approx(0.2)
    assert LinearTransformer.from_config(load_config("tiny", position_embedding="absolute")).pe == "absolute"
    with pytest.raises(ValueError, match="pe must be"):
        LinearTransformer(pe="learned")
    with pytest.raises(ValueError, match="blocks"):
        LinearTransformer(blocks=["self", "global"])
    with pytest.raises(ValueError, match="ref_feats"):
        LinearTransformer(d=32, num_heads=2)(torch.rand(4, 16), torch.rand(3, 32), torch.rand(4, 3), torch.rand(3, 3))
    with pytest.raises(ValueError, match="src_points"):
        LinearTransformer(d=32, num_heads=2)(torch.rand(4, 32), torch.rand(3, 32), torch.rand(4, 3), torch.rand(2, 3))


def test_empty_cloud_is_handled():
    ltm = LinearTransformer(d=32, num_heads=2)
    ref, src, rp, sp = _inputs()
    r, s = ltm(ref, src[:0], rp, sp[:0])
    assert r.shape == (37, 32) and s.shape == (0, 32) and torch.isfinite(r).all()


@pytest.mark.parametrize("pe,rope_in_cross", [("rope", False), ("rope", True), ("absolute", False), ("none", False)])
def test_forward_pairs_equals_per_pair_forward_and_gradients(pe, rope_in_cross, assert_pairs_match_single):
    """The zero-padded batch of 2B regions (sizes 0 to 11, far-apart pairs) gives every pair the
    same features and the weights the same gradients as B separate forwards (float64)."""
    torch.manual_seed(1)
    ltm = LinearTransformer(d=36, num_heads=2, pe=pe, pe_scale=0.05, rope_in_cross=rope_in_cross).double()
    ref_sizes, src_sizes = [5, 11, 0], [7, 3, 4]
    ref_p = [torch.randn(n, 3, dtype=torch.float64) * 0.2 + 10 * i for i, n in enumerate(ref_sizes)]
    src_p = [torch.randn(n, 3, dtype=torch.float64) * 0.2 - 5 * i for i, n in enumerate(src_sizes)]
    ref_f = [torch.randn(n, 36, dtype=torch.float64) for n in ref_sizes]
    src_f = [torch.randn(n, 36, dtype=torch.float64) for n in src_sizes]
    weights = [torch.randn(n, 36, dtype=torch.float64) for n in ref_sizes + src_sizes]
    assert_pairs_match_single(
        ltm, [ltm(*a) for a in zip(ref_f, src_f, ref_p, src_p)], ltm.forward_pairs(ref_f, src_f, ref_p, src_p), weights
    )


def test_linear_attention_key_mask_shape_is_checked():
    from oaaformer.modules.fine.linear_attention import linear_attention

    q = torch.randn(2, 4, 1, 6)
    with pytest.raises(ValueError, match="key_mask"):
        linear_attention(q, q, q, key_mask=torch.ones(2, 3, dtype=torch.bool))


@pytest.mark.parametrize("pe,rope_in_cross", [("rope", False), ("rope", True), ("absolute", False), ("none", False)])
def test_a_single_pair_runs_as_a_padded_batch_on_a_gpu(pe, rope_in_cross, assert_pairs_match_single, monkeypatch):
    """On a GPU (its device form, taken here on the CPU) one pair's two regions of different sizes
    run through each self layer together, the cross layers unpadded; the result and gradients
    equal :meth:`forward`."""
    from oaaformer.modules import device_strategy
    from oaaformer.modules.fine.ltm import LinearTransformerLayer

    monkeypatch.setattr(device_strategy, "CACHE_FRIENDLY_DEVICES", set())
    calls = []
    padded = LinearTransformerLayer.forward_padded
    monkeypatch.setattr(LinearTransformerLayer, "forward_padded", lambda *a: calls.append(1) or padded(*a))
    torch.manual_seed(3)
    ltm = LinearTransformer(d=36, num_heads=2, pe=pe, pe_scale=0.05, rope_in_cross=rope_in_cross).double()
    ref_p, src_p = [torch.randn(13, 3, dtype=torch.float64) * 0.2], [torch.randn(8, 3, dtype=torch.float64) * 0.2]
    ref_f, src_f = [torch.randn(13, 36, dtype=torch.float64)], [torch.randn(8, 36, dtype=torch.float64)]
    weights = [torch.randn(13, 36, dtype=torch.float64), torch.randn(8, 36, dtype=torch.float64)]
    batched = ltm.forward_pairs(ref_f, src_f, ref_p, src_p)
    assert len(calls) == 3  # the three self layers, both regions at once
    assert_pairs_match_single(ltm, [ltm(ref_f[0], src_f[0], ref_p[0], src_p[0])], batched, weights)

"""Overlap heads (paper Eqs. 1-4): ODM steps against a hand composition, the single-key message,
weight-map scale, MLP head."""

import math

import pytest
import torch

from oaaformer.modules.overlap import OverlapMLPHead, OverlapRegionDetection, build_overlap_head


def test_odm_matches_hand_composition():
    torch.manual_seed(0)
    d = 16
    odm = OverlapRegionDetection(d, 4)
    hq, hp = torch.randn(7, d), torch.randn(5, d)
    ho_q, ho_p, o_q, o_p = odm(hq, hp)
    # steps 1-2: tokens from max-pooling, updated over their own cloud
    gq = odm.token_layer(hq.max(0, keepdim=True)[0], hq)
    gp = odm.token_layer(hp.max(0, keepdim=True)[0], hp)
    # step 3: features from the *other* cloud's token
    torch.testing.assert_close(ho_q, odm.feature_layer(hq, gp))
    torch.testing.assert_close(ho_p, odm.feature_layer(hp, gq))
    # steps 4-5 with s = 1/sqrt(d) and the cloud's *own* token
    w = torch.sigmoid((ho_q @ gq.t()) / math.sqrt(d))
    ref = torch.sigmoid(((1 + w) * ho_q) @ odm.score.weight.t() + odm.score.bias).squeeze(-1)
    torch.testing.assert_close(o_q, ref)
    assert o_q.shape == (7,) and o_p.shape == (5,)
    assert bool(((o_q > 0) & (o_q < 1)).all())


def test_odm_single_key_message_is_row_constant():
    """With one key the softmax is 1: every row receives Linear(W_v G + b_v), rows stay distinct."""
    torch.manual_seed(0)
    odm = OverlapRegionDetection(8, 2)
    h, g = torch.randn(6, 8), torch.randn(1, 8)
    att = odm.feature_layer.attention
    msg = att(h, g)
    torch.testing.assert_close(msg, att.proj_v(g).expand(6, -1))
    out = odm.feature_layer(h, g)
    assert (out[0] - out[1]).abs().max() > 1e-3


def test_logit_scale_changes_scores():
    torch.manual_seed(0)
    a = OverlapRegionDetection(16, 4)
    b = OverlapRegionDetection(16, 4, logit_scale=1.0)  # the paper's literal form
    b.load_state_dict(a.state_dict())
    hq, hp = torch.randn(7, 16), torch.randn(5, 16)
    assert (a(hq, hp)[2] - b(hq, hp)[2]).abs().max() > 1e-6
    torch.testing.assert_close(a(hq, hp)[0], b(hq, hp)[0])


def test_mlp_head():
    torch.manual_seed(0)
    head = build_overlap_head("mlp", 8, 2)
    assert isinstance(head, OverlapMLPHead)
    hq, hp = torch.randn(4, 8), torch.randn(3, 8)
    oq, op, sq, sp = head(hq, hp)
    assert oq is hq and op is hp
    ref = torch.sigmoid(head.out(torch.relu(head.hidden(hq)))).squeeze(-1)
    torch.testing.assert_close(sq, ref)
    with pytest.raises(ValueError):
        build_overlap_head("attn", 8, 2)


@pytest.mark.parametrize("head", ["odm", "mlp"])
def test_scores_keep_their_gradient_under_bf16_autocast(head):
    """A confidently wrong head (score logits ~ +8 on label-0 superpoints): in bf16 the sigmoid
    would be exactly 1.0 and the clamped BCE would give no gradient; the scores run in float32, so
    the bias gradient equals the float32 one (about +1 per superpoint, mean over them)."""
    from oaaformer.losses.overlap import overlap_bce

    torch.manual_seed(0)
    module = build_overlap_head(head, 32, 4)
    last = module.score if head == "odm" else module.out
    with torch.no_grad():
        last.weight.mul_(1e-3)
        last.bias.fill_(8.0)
    ref, src = torch.randn(20, 32), torch.randn(15, 32)
    grads = {}
    for mode in ("fp32", "bf16"):
        module.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode == "bf16"):
            _, _, ref_o, _ = module(ref, src)
        assert ref_o.dtype == torch.float32
        overlap_bce(ref_o, torch.zeros(20)).backward()
        grads[mode] = float(last.bias.grad)
    assert grads["fp32"] == pytest.approx(1.0, abs=1e-3)
    assert grads["bf16"] == pytest.approx(grads["fp32"], rel=1e-2), grads


@pytest.mark.parametrize("head", ["odm", "mlp"])
@pytest.mark.parametrize("ref_sizes,src_sizes,gpu_form", [((4, 9, 1), (6, 2, 5), False), ((7,), (3,), True)])
def test_forward_pairs_equals_per_pair_forward_and_gradients(head, ref_sizes, src_sizes, gpu_form, monkeypatch):
    """The padded batch of 2B clouds (1 to 9 superpoints; on a GPU also the two clouds of a single
    pair) gives every pair the same features, scores and gradients as B separate forwards (float64)."""
    from oaaformer.modules import device_strategy

    if gpu_form:
        monkeypatch.setattr(device_strategy, "CACHE_FRIENDLY_DEVICES", set())
    torch.manual_seed(2)
    module = build_overlap_head(head, 16, 4).double()
    ref = [torch.randn(n, 16, dtype=torch.float64, requires_grad=True) for n in ref_sizes]
    src = [torch.randn(n, 16, dtype=torch.float64, requires_grad=True) for n in src_sizes]
    weights = [[torch.randn_like(t) for t in (r, s)] for r, s in zip(ref, src)]

    def objective(outputs):
        total = 0.0
        for (h_r, h_s, o_r, o_s), (w_r, w_s) in zip(outputs, weights):
            total = total + (w_r * h_r).sum() + (w_s * h_s).sum() + (o_r * w_r[:, 0]).sum() + (o_s * w_s[:, 0]).sum()
        module.zero_grad()
        for t in ref + src:
            t.grad = None
        total.backward()
        return (
            [p.grad.clone() for p in module.parameters() if p.grad is not None],
            [t.grad.clone() for t in ref + src],
        )

    single = [module(r, s) for r, s in zip(ref, src)]
    want = objective(single)
    batched = module.forward_pairs(ref, src)
    got = objective(batched)
    for a, b in zip(batched, single):
        for x, y in zip(a, b):
            torch.testing.assert_close(x, y, rtol=1e-10, atol=1e-12)
    for xs, ys in zip(got, want):
        assert len(xs) == len(ys)
        for x, y in zip(xs, ys):
            torch.testing.assert_close(x, y, rtol=1e-9, atol=1e-12)

"""OAAFormer model: shapes for B = 1 and 2, batching, gradients, ablation switches, GeoTr path,
GT independence of the estimate."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

import oaaformer
from oaaformer import compute_loss
from oaaformer.modules.matching import extract_correspondences, gather_patches, patch_similarity

# Calibrated-style limits: every list width is capped, so batching never changes a pair's result.
TINY_LIMITS = "backbone.neighbor_limits=[12, 16, 20]"


def tiny_config(*overrides, **kwargs):
    return oaaformer.load_config("tiny", TINY_LIMITS, *overrides, **kwargs)


def build(cfg, seed=0):
    torch.manual_seed(seed)
    return oaaformer.build_model(cfg)


def check_pair(p, cfg, training):
    a, b = p["ref_points_c"].shape[0], p["src_points_c"].shape[0]
    d = cfg.coarse.output_dim
    assert p["ref_feats_c"].shape == (a, d) and p["src_feats_c"].shape == (b, d)
    torch.testing.assert_close(p["ref_feats_c"].norm(dim=1), torch.ones(a))
    assert p["ref_overlap"].shape == (a,) and p["src_overlap"].shape == (b,)
    assert bool(((p["ref_overlap"] >= 0) & (p["ref_overlap"] <= 1)).all())
    m = p["coarse_matches"]
    assert m.dtype == torch.int64 and m.shape[1] == 2 and p["coarse_scores"].shape == (m.shape[0],)
    assert bool((m[:, 0] < a).all()) and bool((m[:, 1] < b).all())
    # patch tables are as wide as the largest patch (at most K); no column is padding everywhere
    K = cfg.coarse_matching.num_points_in_patch
    Kr, Ks = p["ref_patch_idx"].shape[1], p["src_patch_idx"].shape[1]
    assert Kr <= K and Ks <= K
    assert Kr == int(p["ref_patch_mask"].sum(1).max()) and Ks == int(p["src_patch_mask"].sum(1).max())
    mf = p["fine_matches"].shape[0]
    assert p["matching_scores"].shape == (mf, Kr + 1, Ks + 1)
    assert p["ref_node_corr_knn_points"].shape == (mf, Kr, 3)
    k = p["corr_scores"].shape[0]
    for key in ("ref_corr_points", "src_corr_points"):
        assert p[key].shape == (k, 3)
    for key in ("ref_corr_indices", "src_corr_indices", "corr_patch"):
        assert p[key].shape == (k,) and p[key].dtype == torch.int64
    assert p["ref_corr_feats"].shape == (k, cfg.backbone.output_dim)
    # correspondences are fine points of their clouds
    torch.testing.assert_close(p["ref_corr_points"], p["ref_points_f"][p["ref_corr_indices"]])
    torch.testing.assert_close(p["src_corr_points"], p["src_points_f"][p["src_corr_indices"]])
    if training:
        assert mf <= cfg.coarse_matching.num_targets
        assert {"gt_node_corr_indices", "ref_overlap_labels"} <= set(p)


@pytest.mark.parametrize("batch_size", [1, 2])
def test_shapes_train_and_eval(make_batch, batch_size):
    cfg = tiny_config()
    model = build(cfg)
    batch = make_batch(list(range(batch_size)), cfg)
    model.train()
    out = model(batch)
    pairs = out["pairs"] if batch_size > 1 else [out]
    assert len(pairs) == batch_size and out["batch_size"] == batch_size
    for p in pairs:
        check_pair(p, cfg, True)
    losses = compute_loss(out, batch, cfg)
    assert set(losses) == {"loss", "coarse", "fine", "overlap"}
    assert all(torch.isfinite(v) for v in losses.values())
    model.eval()
    with torch.no_grad():
        out = model(batch, estimate=False)
    for p in out["pairs"] if batch_size > 1 else [out]:
        check_pair(p, cfg, False)
        assert torch.equal(p["fine_matches"], p["coarse_matches"])
        assert "gt_node_corr_indices" not in p  # eval computes no GT unless asked


def test_batch_of_two_equals_single_pairs(make_batch):
    """Stacked batches: every pair's result equals running that pair alone (eval mode)."""
    cfg = tiny_config()
    model = build(cfg).eval()
    with torch.no_grad():
        both = model(make_batch([0, 1], cfg), estimate=False)
        singles = [model(make_batch([i], cfg), estimate=False) for i in (0, 1)]
    for p2, p1 in zip(both["pairs"], singles):
        torch.testing.assert_close(p2["ref_feats_c"], p1["ref_feats_c"], rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(p2["src_overlap"], p1["src_overlap"], rtol=1e-4, atol=1e-4)
        assert torch.equal(p2["coarse_matches"], p1["coarse_matches"])
        torch.testing.assert_close(p2["matching_scores"], p1["matching_scores"], rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize("overrides", [(), ("model.position_embedding=absolute",)])
def test_training_batch_equals_single_pairs_with_gradients(make_batch, overrides):
    """Training mode (sampled GT matches, padded coarse transformer and LTM batches): each pair of a
    batch of three gets the same outputs as three single forwards drawing the same random samples,
    and the batch loss is their mean with the mean of their gradients (float32: equal up to
    summation order)."""
    cfg = tiny_config(*overrides)
    model = build(cfg).train()

    def grads(loss):
        model.zero_grad()
        loss.backward()
        return {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None}

    torch.manual_seed(5)
    singles, losses = [], []
    for i in range(3):
        batch = make_batch([i], cfg)
        singles.append(model(batch))
        losses.append(compute_loss(singles[-1], batch, cfg)["loss"])
    single_loss = sum(losses) / 3
    single_grads = grads(single_loss)
    torch.manual_seed(5)
    batch = make_batch([0, 1, 2], cfg)
    out = model(batch)
    batched_loss = compute_loss(out, batch, cfg)["loss"]
    batched_grads = grads(batched_loss)
    for p3, p1 in zip(out["pairs"], singles):
        for key in ("fine_matches", "ref_region", "src_region", "corr_patch"):
            assert torch.equal(p3[key], p1[key]), key
        for key in ("matching_scores", "ref_feats_c", "src_overlap", "ref_corr_feats"):
            torch.testing.assert_close(p3[key], p1[key], rtol=1e-4, atol=1e-5, msg=key)
    torch.testing.assert_close(batched_loss, single_loss, rtol=1e-5, atol=1e-6)
    assert set(batched_grads) == set(single_grads)
    largest = max(float(g.abs().max()) for g in single_grads.values())
    for k in single_grads:
        if is_softmax_invariant(k):  # exactly zero in exact arithmetic: only rounding noise
            continue
        # biases in front of a GroupNorm have zero gradient up to rounding: compare those at the
        # scale of the model's gradients
        scale = single_grads[k].abs().max().clamp(min=1e-3 * largest)
        # the backbone normalises one pair with F.group_norm and a batch with the per-pair formula
        # of segment_group_norm: float32 rounding of the two differs by ~5e-3 of the largest
        # gradient there (both paths agree to 1e-6 when forced to the same formula); the layers
        # batched here (coarse transformer, LTM, Sinkhorn) agree to ~6e-6
        tol = 2e-2 if k.startswith("backbone.") else 1e-4
        torch.testing.assert_close(batched_grads[k] / scale, single_grads[k] / scale, rtol=0, atol=tol, msg=k)


# Parameters whose only effect is a per-query constant inside a softmax (exactly zero gradient):
# the key bias and the position-projection bias of softmax attention, the GSE biases (constant
# over all pairs), and the query/key projections of the ODM step-3 layer, whose attention has a
# single key (paper Eq. 2). They are kept for parity with the reference layers.
def is_softmax_invariant(name: str) -> bool:
    return (
        name.endswith("attention.proj_k.bias")
        or name.endswith("attention.proj_p.bias")
        or name in ("transformer.embedding.proj_d.bias", "transformer.embedding.proj_a.bias")
        or name.startswith("overlap_head.feature_layer.attention.proj_q.")
        or name.startswith("overlap_head.feature_layer.attention.proj_k.")
    )


@pytest.mark.parametrize(
    "overrides",
    [
        (),  # full OAAFormer
        ("model.overlap_head=mlp", "model.position_embedding=absolute"),
        ("model.soft_matching=false", "model.overlap_detection=false", "model.linear_transformer=false"),  # GeoTr
    ],
)
def test_gradients_reach_every_parameter(make_batch, overrides):
    cfg = tiny_config(*overrides)
    model = build(cfg).train()
    batch = make_batch([0], cfg)
    torch.manual_seed(1)
    out = model(batch)
    compute_loss(out, batch, cfg)["loss"].backward()
    dead = []
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        scale = p.grad.abs().max().item()
        if is_softmax_invariant(name):
            assert scale < 1e-5, (name, scale)
            dead.append(name)
        else:
            assert scale > 0, f"{name} receives no gradient"
    # the invariant ones really are dead: perturbing them leaves every output unchanged
    model.eval()
    with torch.no_grad():
        ref = model(batch, estimate=False)
        for name, p in model.named_parameters():
            if name in dead:
                p.add_(torch.randn_like(p))
        new = model(batch, estimate=False)
    torch.testing.assert_close(new["ref_feats_c"], ref["ref_feats_c"], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(new["ref_overlap"], ref["ref_overlap"], rtol=1e-4, atol=1e-4)


def _shared_copy(cfg_a, cfg_b, seed=0):
    """Two models with the same weights on every module they share."""
    a = build(cfg_a, seed)
    b = build(cfg_b, seed + 1)
    missing = b.load_state_dict(a.state_dict(), strict=False)
    assert not [k for k in missing.missing_keys if not k.startswith(("overlap_head", "ltm"))]
    return a.eval(), b.eval()


def test_switch_soft_matching(make_batch):
    base = tiny_config()
    a, b = _shared_copy(base, tiny_config("model.soft_matching=false"))
    batch = make_batch([0], base)
    with torch.no_grad():
        oa, ob = a(batch, estimate=False), b(batch, estimate=False)
    torch.testing.assert_close(oa["ref_feats_c"], ob["ref_feats_c"])
    from oaaformer.modules.coarse_matching import dual_topk_matching, soft_matching

    expect = dual_topk_matching(
        ob["ref_feats_c"],
        ob["src_feats_c"],
        ob["ref_node_masks"],
        ob["src_node_masks"],
        base.coarse_matching.num_correspondences,
        ob["ref_overlap"],
        ob["src_overlap"],
        base.overlap.theta_o,
    )
    assert torch.equal(ob["coarse_matches"], expect.matches)
    smm = soft_matching(
        oa["ref_feats_c"],
        oa["src_feats_c"],
        oa["ref_points_c"],
        oa["src_points_c"],
        oa["ref_node_masks"],
        oa["src_node_masks"],
        oa["ref_overlap"],
        oa["src_overlap"],
        tau=base.coarse_matching.tau,
        theta_m=base.coarse_matching.theta_m,
        k_s=base.coarse_matching.k_s,
        theta_o=base.overlap.theta_o,
        fallback_k=base.coarse_matching.num_correspondences,
    )
    assert torch.equal(oa["coarse_matches"], smm.matches)
    assert not torch.equal(oa["coarse_matches"], ob["coarse_matches"])


@pytest.mark.parametrize("override", ["model.overlap_detection=false", "model.overlap_head=mlp"])
def test_switch_overlap_head(make_batch, override):
    base = tiny_config()
    a, b = _shared_copy(base, tiny_config(override))
    batch = make_batch([0], base)
    with torch.no_grad():
        oa, ob = a(batch, estimate=False), b(batch, estimate=False)
    assert (oa["ref_feats_c"] - ob["ref_feats_c"]).abs().max() > 1e-3
    if override.endswith("false"):
        assert b.overlap_head is None
        assert torch.equal(ob["ref_overlap"], torch.ones_like(ob["ref_overlap"]))
        # H_o = H: the features are the normalised transformer output
        with torch.no_grad():
            h, _ = b.transformer(ob["ref_points_c"], ob["src_points_c"], *_coarse_feats(b, batch))
        torch.testing.assert_close(ob["ref_feats_c"], F.normalize(h, dim=1))
    else:
        assert (oa["ref_overlap"] - ob["ref_overlap"]).abs().max() > 1e-3


def _coarse_feats(model, batch):
    segs = [None] * len(batch["points"])
    fc, _ = model.backbone(
        batch["features"], batch["points"], batch["neighbors"], batch["subsampling"], batch["upsampling"], segs, 1
    )
    n = int(batch["lengths"][-1][0])
    return fc[:n], fc[n:]


@pytest.mark.parametrize(
    "override", ["model.linear_transformer=false", "model.position_embedding=absolute", "model.position_embedding=none"]
)
def test_switch_fine_level(make_batch, override):
    base = tiny_config()
    a, b = _shared_copy(base, tiny_config(override))
    if override.endswith("false"):
        assert b.ltm is None
    else:
        b.ltm.load_state_dict(a.ltm.state_dict())
    batch = make_batch([0], base)
    with torch.no_grad():
        oa, ob = a(batch, estimate=False), b(batch, estimate=False)
    assert torch.equal(oa["coarse_matches"], ob["coarse_matches"])  # coarse level untouched
    assert (oa["matching_scores"] - ob["matching_scores"]).abs().max() > 1e-4


def geotr_reference(model, batch, cfg):
    """GeoTransformer's forward (its experiments' model.py, eval mode), composed independently:
    dense point-to-node partition, plain dual-normalised top-k, patch gather, OT, extraction."""
    k = cfg.coarse_matching.num_points_in_patch
    fc, ff = model.backbone(
        batch["features"],
        batch["points"],
        batch["neighbors"],
        batch["subsampling"],
        batch["upsampling"],
        [None] * len(batch["points"]),
        1,
    )
    lc, lf = batch["lengths"][-1], batch["lengths"][cfg.fine.fine_level - 1]
    pc, pf = batch["points"][-1], batch["points"][cfg.fine.fine_level - 1]
    rpc, spc, rpf, spf = pc[: lc[0]], pc[lc[0] :], pf[: lf[0]], pf[lf[0] :]
    rff, sff = ff[: lf[0]], ff[lf[0] :]

    def partition(points, nodes):
        d = torch.cdist(nodes.double(), points.double()) ** 2  # (M, N)
        p2n = d.min(0)[1]
        masks = torch.zeros(nodes.shape[0], dtype=torch.bool)
        masks[p2n] = True
        own = torch.zeros_like(d, dtype=torch.bool)
        own[p2n, torch.arange(points.shape[0])] = True
        d = d.masked_fill(~own, 1e12)
        idx = d.topk(k, dim=1, largest=False)[1]
        knn_masks = p2n[idx] == torch.arange(nodes.shape[0]).unsqueeze(1)
        return masks, idx.masked_fill(~knn_masks, points.shape[0]), knn_masks

    rm, ridx, rkm = partition(rpf, rpc)
    sm, sidx, skm = partition(spf, spc)
    rh, sh = model.transformer(rpc, spc, fc[: lc[0]], fc[lc[0] :])
    rh, sh = F.normalize(rh, dim=1), F.normalize(sh, dim=1)
    ri, si = torch.nonzero(rm)[:, 0], torch.nonzero(sm)[:, 0]
    s = torch.exp(-torch.clamp(2 - 2 * rh[ri] @ sh[si].t(), min=0))
    s = (s / s.sum(1, keepdim=True)) * (s / s.sum(0, keepdim=True))
    n = min(cfg.coarse_matching.num_correspondences, s.numel())
    _, flat = s.view(-1).topk(n)
    matches = torch.stack([ri[flat // s.shape[1]], si[flat % s.shape[1]]], 1)
    pb = gather_patches(matches, ridx, rkm, sidx, skm, rpf, spf, rff, sff)
    scores = model.optimal_transport(patch_similarity(pb.ref_feats, pb.src_feats), pb.ref_masks, pb.src_masks)
    pm = cfg.point_matching
    corr = extract_correspondences(scores, pb, pm.topk, pm.threshold, pm.mutual)
    return matches, scores, corr


def test_all_off_is_geotransformer(make_batch):
    cfg = tiny_config("model.soft_matching=false", "model.overlap_detection=false", "model.linear_transformer=false")
    model = build(cfg).eval()
    assert model.overlap_head is None and model.ltm is None
    batch = make_batch([1], cfg)
    with torch.no_grad():
        out = model(batch, estimate=False)
        matches, scores, corr = geotr_reference(model, batch, cfg)
    assert torch.equal(out["coarse_matches"], matches)
    # the model's patch tables stop at the largest patch; GeoTr pads every patch to K: the slots
    # it has beyond are pads (no mass) and the rest agree
    from oaaformer.models.oaaformer import _drop_padding

    Kr, Ks = out["ref_patch_idx"].shape[1], out["src_patch_idx"].shape[1]
    assert Kr < cfg.coarse_matching.num_points_in_patch
    assert float(scores[:, Kr:-1].exp().max()) == 0 and float(scores[:, :, Ks:-1].exp().max()) == 0
    torch.testing.assert_close(out["matching_scores"], _drop_padding(scores, Kr, Ks), rtol=1e-4, atol=1e-4)
    assert torch.equal(out["ref_corr_indices"], corr.ref_corr_indices)
    assert torch.equal(out["src_corr_indices"], corr.src_corr_indices)
    # and the full model is not the same computation
    full = build(tiny_config()).eval()
    full.load_state_dict(model.state_dict(), strict=False)
    with torch.no_grad():
        other = full(batch, estimate=False)
    assert not torch.equal(other["coarse_matches"], matches) or (other["matching_scores"] - scores).abs().max() > 1e-4


def test_eval_estimate_ignores_ground_truth(make_batch):
    cfg = tiny_config()
    model = build(cfg).eval()
    batch = make_batch([0], cfg)
    perturbed = dict(batch)
    t = batch["transform"].clone()
    t[:, :3, 3] += 0.7
    t[:, :3, :3] = t[:, :3, :3] @ torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    perturbed["transform"] = t
    no_gt = {k: v for k, v in batch.items() if k != "transform"}
    with torch.no_grad():
        outs = [model(batch), model(perturbed), model(perturbed, compute_gt=True), model(no_gt)]
    for o in outs[1:]:
        torch.testing.assert_close(o["transform"], outs[0]["transform"], rtol=0, atol=0)
        assert torch.equal(o["ref_corr_indices"], outs[0]["ref_corr_indices"])
    assert "gt_node_corr_indices" in outs[2] and "gt_node_corr_indices" not in outs[1]
    with pytest.raises(ValueError):
        model.train()(no_gt)


def test_bad_config_and_batch():
    with pytest.raises(ValueError):
        build(tiny_config("coarse.input_dim=64"))
    with pytest.raises(ValueError):
        build(tiny_config("model.overlap_head=attn"))


def test_bf16_autocast_keeps_geometry_in_float32(make_batch):
    """The trainer runs bf16 autocast on CUDA: GT, partition and matching inputs stay float32."""
    cfg = tiny_config()
    model = build(cfg).train()
    batch = make_batch([0, 1], cfg)
    torch.manual_seed(0)
    ref = model(batch)
    torch.manual_seed(0)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(batch)
    for p, q in zip(out["pairs"], ref["pairs"]):
        assert torch.equal(p["gt_node_corr_indices"], q["gt_node_corr_indices"])
        assert torch.equal(p["gt_node_corr_overlaps"], q["gt_node_corr_overlaps"])
        assert torch.equal(p["ref_patch_idx"], q["ref_patch_idx"])
        assert p["ref_feats_c"].dtype == torch.float32 and p["ref_overlap"].dtype == torch.float32
    losses = compute_loss(out, batch, cfg)
    losses["loss"].backward()
    assert all(torch.isfinite(v) for v in losses.values())


def test_decoder_only_upsampling_gives_the_same_forward(make_batch, pair_items):
    """The batch that registration, evaluation and training collate (upsampling only where and as
    far as the decoder reads it) gives the forward of the full batch, bit for bit."""
    from oaaformer.data import collate

    cfg = tiny_config()
    model = build(cfg).eval()
    full = make_batch([0, 1], cfg)
    lean = collate([pair_items[0], pair_items[1]], cfg, full_upsampling=False)
    assert [u.shape[1] for u in lean["upsampling"]] == [
        1 if lv >= cfg.fine.fine_level - 1 else 0 for lv in range(cfg.backbone.num_stages - 1)
    ]
    with torch.no_grad():
        a, b = model(full, estimate=False), model(lean, estimate=False)
    for pa, pb in zip(a["pairs"], b["pairs"]):
        for key in ("ref_feats_c", "coarse_matches", "matching_scores", "corr_scores", "ref_corr_points"):
            assert torch.equal(pa[key], pb[key]), key

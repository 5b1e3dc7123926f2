"""GeoTransformer parity: the all-modules-off OAAFormer against the official code (test oracle).

For the 3DMatch, KITTI and ModelNet experiments, the official model (its experiment folder's
config.py / backbone.py / model.py / loss.py, random weights) and ours with its weights mapped by
name (oaaformer.io.geotransformer_weights) run on the same real input in float64:

* input preparation: every subsampled level the same points in the same order, bit for bit (our
  grid subsampling follows its float32 arithmetic and its hash map's order, which the next
  level's float32 sums depend on), also on whole real fragments; level 0 and every neighbour
  table equal (up to the order of equidistant neighbours);
* on the official input pyramid: backbone features per level, coarse features after the
  transformer, superpoint correspondences, Sinkhorn matching matrices, final correspondences,
  transform and the loss terms for the same ground truth.

Tolerances: float64 stages 1e-9 absolute on features of magnitude <= ~100 (measured ~1e-13);
stages our model runs in float32 by design (normalised coarse features, matching; the precision
policy of docs/design.md, Conventions) 1e-5; the transform 1e-5 (its LGR runs in float32: it allocates float32
buffers; ours solves in float64). Discrete outputs (indices, matches) exactly equal.

Inputs are cropped (3DMatch, KITTI) to keep the official float64 forward within seconds on two
cores. Deliberate difference: kernel points (the fixed table vs its random rotation + noise;
docs/design.md, Design decisions), shown in
``test_fixed_kernel_points_are_the_only_backbone_difference``.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

import oaaformer
from oaaformer.io.geotransformer_weights import convert_state_dict, map_key

LIMITS = {"3dmatch": [38, 36, 36, 38], "kitti": [40, 38, 36, 36, 36], "modelnet": [40, 36, 36]}
F64 = dict(rtol=0, atol=1e-9)
F32 = dict(rtol=0, atol=1e-5)


# ---------------------------------------------------------------------------------------- inputs


def _threedmatch_pair(root):
    d = root / "3dmatch" / "pairs" / "regtr_redkitchen_0_5"
    ref = torch.load(d / "cloud_bin_0.pth", weights_only=False).astype(np.float32)
    src = torch.load(d / "cloud_bin_5.pth", weights_only=False).astype(np.float32)
    T = np.asarray(json.loads((d / "gt.json").read_text())["T_source_to_target"], np.float64)
    c = ref.mean(0)  # a 0.7 m ball about the reference centre, the same ball in the source
    src_in_ref = src @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)
    return ref[np.linalg.norm(ref - c, axis=1) < 0.7], src[np.linalg.norm(src_in_ref - c, axis=1) < 0.7], T


def _kitti_pair(root):
    from oaaformer.data.kitti import relative_velodyne_pose
    from oaaformer.ops import grid_subsample

    k = root / "kitti"
    poses = np.loadtxt(k / "metadata" / "poses" / "00.txt").reshape(-1, 3, 4)
    tr = next(
        line for line in (k / "metadata" / "calib" / "00_calib.txt").read_text().splitlines() if line.startswith("Tr:")
    )
    tr = np.vstack([np.array(tr.split()[1:], np.float64).reshape(3, 4), [0, 0, 0, 1]])

    def pose(i):
        return np.vstack([poses[i], [0, 0, 0, 1]])

    def scan(i):  # the official KITTI data is voxelised at 0.3 m; a 15 m disc keeps the test fast
        p = np.fromfile(k / "sequences" / "00" / "velodyne" / f"{i:06d}.bin", np.float32).reshape(-1, 4)[:, :3]
        p = p[np.linalg.norm(p[:, :2], axis=1) < 15.0]
        return np.asarray(grid_subsample(p, np.array([len(p)]), 0.3).points, np.float32)

    return scan(94), scan(95), relative_velodyne_pose(pose(95), pose(94), tr)


def _modelnet_pair(root):
    from oaaformer.data.modelnet import modelnet_sample

    lines = [x for x in (root / "modelnet" / "meshes" / "chair_0001.off").read_text().split("\n") if x.strip()]
    head = lines[0].strip()
    counts = (lines[0][3:] if head != "OFF" else lines[1]).split()
    start = 1 if head != "OFF" else 2
    v = np.array([list(map(float, x.split()[:3])) for x in lines[start : start + int(counts[0])]], np.float32)
    v = (v - v.mean(0)) / np.linalg.norm(v - v.mean(0), axis=1).max()  # ModelNet40: unit sphere
    raw = v[np.random.default_rng(0).choice(len(v), 2048, replace=False)]
    s = modelnet_sample(raw, 0.7, index=0, noise=False)
    return s["ref_points"], s["src_points"], s["transform"]


PAIRS = {"3dmatch": _threedmatch_pair, "kitti": _kitti_pair, "modelnet": _modelnet_pair}


# ------------------------------------------------------------------------------------------ runs


@pytest.fixture(scope="module")
def cases(geotransformer_official, shared_data):
    cache = {}

    def get(preset):
        if preset not in cache:
            cache[preset] = _run(geotransformer_official, shared_data, preset)
        return cache[preset]

    return get


def _run(official, root, preset):
    g = official.helper
    exp = official.experiment(preset)
    ref, src, T = PAIRS[preset](root)
    theirs = exp.build_model(seed=0).eval()
    state, cfg = convert_state_dict(theirs.state_dict())
    # the exact structure embedding (the default interpolates tables of it within 1e-5, a
    # documented speed decision: test_coarse_transformer checks that bound separately)
    cfg = dataclasses.replace(
        cfg,
        backbone=dataclasses.replace(cfg.backbone, neighbor_limits=LIMITS[preset]),
        coarse=dataclasses.replace(cfg.coarse, embedding_table="off"),
    )
    ours = oaaformer.build_model(cfg)
    ours.load_state_dict(state, strict=True)
    ours = ours.double().eval()
    theirs = theirs.double()
    theirs.fine_matching = g.Float32Module(theirs.fine_matching)

    points = torch.from_numpy(np.concatenate([ref, src]).astype(np.float32))
    lengths = torch.tensor([len(ref), len(src)])
    data = official.precompute(points, lengths, exp.cfg, LIMITS[preset])
    our_collate = oaaformer.data.collate([{"ref_points": ref, "src_points": src, "transform": T}], cfg)
    data["points"] = [p.double() for p in data["points"]]
    data["features"] = torch.ones(len(points), 1, dtype=torch.float64)
    data["transform"] = torch.from_numpy(np.asarray(T, np.float64))
    data["batch_size"] = 1
    batch = {k: data[k] for k in ("points", "lengths", "neighbors", "subsampling", "upsampling", "features")}
    batch.update(transform=data["transform"].unsqueeze(0), batch_size=1)

    feats, ot_inputs = {}, {}
    num = cfg.backbone.num_stages
    blocks = [n for n, _ in theirs.named_modules() if n.startswith("backbone.") and n.count(".") == 1]
    handles = []
    for name in blocks:
        handles.append(
            theirs.get_submodule(name).register_forward_hook(
                lambda m, i, o, n=name: feats.__setitem__(("theirs", n), o)
            )
        )
        handles.append(
            ours.get_submodule(map_key(name + ".", num)[:-1]).register_forward_hook(
                lambda m, i, o, n=name: feats.__setitem__(("ours", n), o)
            )
        )
    handles.append(theirs.optimal_transport.register_forward_hook(lambda m, i, o: ot_inputs.update(args=i, out=o)))
    with torch.no_grad(), g.cpu_only():
        out_theirs = theirs(data)
        # its loss mixes float32 GT overlaps into float64 features: run it in float32 (as ours)
        f32 = {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in out_theirs.items()}
        loss_theirs = exp.build_loss()(f32, {**data, "transform": data["transform"].float()})
    with torch.no_grad():
        out_ours = ours(batch, compute_gt=True)
        loss_ours = oaaformer.compute_loss(out_ours, batch, cfg)
    for h in handles:
        h.remove()
    return dict(
        preset=preset,
        cfg=cfg,
        exp=exp,
        theirs=theirs,
        ours=ours,
        data=data,
        batch=batch,
        our_collate=our_collate,
        feats=feats,
        blocks=blocks,
        ot=ot_inputs,
        out_theirs=out_theirs,
        out_ours=out_ours,
        loss_theirs=loss_theirs,
        loss_ours=loss_ours,
        ref=ref,
        src=src,
    )


def _equal_up_to_ties(theirs_idx, ours_idx, q, s, what):
    """Neighbour tables equal up to the order of equidistant neighbours (and which of them a
    truncated row keeps): same width, same distance sequence per row (1e-6), and the same index
    set among the neighbours strictly nearer than each row's last kept distance."""
    assert theirs_idx.shape == ours_idx.shape, what
    pad = s.shape[0]
    sp = torch.cat([s, s.new_full((1, 3), 1e6)])

    def dist(idx):
        return (sp[idx] - q.unsqueeze(1)).norm(dim=-1)

    dt, do = dist(theirs_idx), dist(ours_idx)
    assert torch.equal(theirs_idx == pad, ours_idx == pad), what
    torch.testing.assert_close(dt, do, rtol=0, atol=1e-6, msg=what)
    last = dt.masked_fill(theirs_idx == pad, -1).max(1, keepdim=True).values
    inner_t = torch.where(dt < last - 1e-6, theirs_idx, pad).sort(1).values
    inner_o = torch.where(do < last - 1e-6, ours_idx, pad).sort(1).values
    assert torch.equal(inner_t, inner_o), what
    return float((theirs_idx == ours_idx).all(1).float().mean())


# ----------------------------------------------------------------------------------------- tests

PRESETS = ["3dmatch", "kitti", "modelnet"]


@pytest.mark.parametrize("preset", PRESETS)
def test_input_preparation(cases, preset):
    """Level 0 is the input; every neighbour table (ours recomputed on the official levels) equals
    the official one up to equidistant neighbours; ours subsample to the same number of levels."""
    from oaaformer.ops import radius_neighbors

    c = cases(preset)
    data, ours, cfg = c["data"], c["our_collate"], c["cfg"]
    assert torch.equal(ours["points"][0], data["points"][0].float())
    assert [x.tolist() for x in ours["lengths"][:1]] == [x.tolist() for x in data["lengths"][:1]]
    pts = [p.float() for p in data["points"]]
    lens = data["lengths"]
    r, lim = cfg.backbone.init_radius, LIMITS[preset]
    for lv in range(cfg.backbone.num_stages):
        rl = r * 2**lv
        nb = torch.as_tensor(radius_neighbors(pts[lv], pts[lv], lens[lv], lens[lv], rl, lim[lv]))
        _equal_up_to_ties(data["neighbors"][lv], nb, pts[lv], pts[lv], f"neighbors[{lv}]")
        if lv + 1 < cfg.backbone.num_stages:
            sub = torch.as_tensor(radius_neighbors(pts[lv + 1], pts[lv], lens[lv + 1], lens[lv], rl, lim[lv]))
            _equal_up_to_ties(data["subsampling"][lv], sub, pts[lv + 1], pts[lv], f"subsampling[{lv}]")
            up = torch.as_tensor(radius_neighbors(pts[lv], pts[lv + 1], lens[lv], lens[lv + 1], 2 * rl, lim[lv + 1]))
            _equal_up_to_ties(data["upsampling"][lv], up, pts[lv], pts[lv + 1], f"upsampling[{lv}]")
    assert len(ours["points"]) == len(data["points"])


def _assert_same_levels(ours_points, ours_lengths, theirs_points, theirs_lengths, what):
    assert len(ours_points) == len(theirs_points), what
    for lv, (po, lo, pt, lt) in enumerate(zip(ours_points, ours_lengths, theirs_points, theirs_lengths)):
        lo, lt = np.asarray(lo).tolist(), np.asarray(lt).tolist()
        assert lo == lt, f"{what} level {lv}: {lo} points per cloud, the official {lt}"
        np.testing.assert_array_equal(
            np.asarray(po, np.float32), np.asarray(pt, np.float32), err_msg=f"{what} level {lv}"
        )


@pytest.mark.parametrize("preset", PRESETS)
def test_grid_subsampling_equals_the_official(cases, preset):
    """Our collate's pyramid is the official one point for point: the same voxel of every point
    (its float32 origin and ``floor((p - o) / v)``, points on voxel faces included: the 3DMatch
    fragments are quantised, so many lie on one), the same float32 barycentres and the same
    order (its hash map's: the next level sums in it)."""
    c = cases(preset)
    ours, data = c["our_collate"], c["data"]
    _assert_same_levels(
        [p.numpy() for p in ours["points"]],
        [x.numpy() for x in ours["lengths"]],
        [p.float().numpy() for p in data["points"]],
        [x.numpy() for x in data["lengths"]],
        preset,
    )


def test_grid_subsampling_equals_the_official_on_whole_fragments(geotransformer_official, shared_data):
    """The whole fragments of the real 3DMatch pair (19k points each), through our pyramid and the
    official input preparation: every level identical. (With ``floor(p / v)`` in float64, level 1
    of cloud_bin_0 had 5182 points against the official 5091.)"""
    from oaaformer.data.pyramid import build_pyramid

    exp = geotransformer_official.experiment("3dmatch")
    bb = exp.cfg.backbone
    d = shared_data / "3dmatch" / "pairs" / "regtr_redkitchen_0_5"
    clouds = [torch.load(d / f, weights_only=False).astype(np.float32) for f in ("cloud_bin_0.pth", "cloud_bin_5.pth")]
    points, lengths = np.concatenate(clouds), np.array([len(x) for x in clouds])
    theirs = geotransformer_official.precompute(
        torch.from_numpy(points), torch.from_numpy(lengths), exp.cfg, LIMITS["3dmatch"]
    )
    ours = build_pyramid(points, lengths, bb.num_stages, bb.init_voxel_size, bb.init_radius, LIMITS["3dmatch"])
    _assert_same_levels(
        ours["points"],
        ours["lengths"],
        [p.numpy() for p in theirs["points"]],
        [x.numpy() for x in theirs["lengths"]],
        "regtr_redkitchen_0_5",
    )
    assert ours["lengths"][1].tolist() == [5091, 4886]


def test_grid_subsampling_equals_the_official_extension_on_adversarial_clouds(geotransformer_official):
    """Lattice clouds (points on voxel faces), clouds whose minimum sits where the official origin
    rounds above it (0.9 with v = 0.1: an index of -1, merged by its linear key into another
    voxel), jittered points, batches of several clouds, one and two threads: the official
    extension's points, in its order."""
    from geotransformer.modules.ops import grid_subsample as official_grid_subsample

    from oaaformer import ops

    rng = np.random.default_rng(0)
    wrapped = 0
    try:
        for trial in range(120):
            step = float(rng.choice([0.025, 0.05, 0.1, 0.3]))
            sizes = rng.integers(1, 300, int(rng.integers(1, 4)))
            clouds = []
            for n in sizes:
                base = 0.9 if trial % 3 == 0 else float(rng.integers(-40, 40)) * step
                c = rng.integers(0, 12, (n, 3)) * step + base
                jitter = rng.random(n) < 0.3
                c[jitter] += rng.random((int(jitter.sum()), 3)) * step
                clouds.append(c.astype(np.float32))
            points, lengths = np.concatenate(clouds), np.array(sizes, np.int64)
            ops.set_num_threads(1 + trial % 2)
            for v in (0.05, 0.1, 0.3, float(rng.choice([0.025, 0.05, 0.1, 0.2]))):
                want = official_grid_subsample(torch.from_numpy(points), torch.from_numpy(lengths), v)
                got = ops.grid_subsample(points, lengths, v)
                np.testing.assert_array_equal(got.lengths, want[1].numpy(), err_msg=f"trial {trial}, v={v}")
                np.testing.assert_array_equal(got.points, want[0].numpy(), err_msg=f"trial {trial}, v={v}")
                vf = np.float32(v)
                for c in clouds:  # the official origin above the minimum: an index of -1 somewhere
                    wrapped += bool((np.floor(c.min(0) * np.float32(1 / np.float64(vf))) * vf > c.min(0)).any())
    finally:
        ops.set_num_threads(None)
    assert wrapped > 0  # the -1 index case was exercised


@pytest.mark.parametrize("preset", PRESETS)
def test_backbone_features_per_level(cases, preset):
    c = cases(preset)
    for name in c["blocks"]:
        a, b = c["feats"][("theirs", name)], c["feats"][("ours", name)]
        assert a.dtype == b.dtype == torch.float64
        torch.testing.assert_close(b, a, **F64, msg=name)


@pytest.mark.parametrize("preset", PRESETS)
def test_coarse_transformer(cases, preset):
    """The transformers on the same coarse points and features, float64 (our model normalises in
    float32 afterwards: its output is compared at float32 tolerance)."""
    c = cases(preset)
    data, theirs, ours = c["data"], c["theirs"], c["ours"]
    lc = int(data["lengths"][-1][0])
    pc = data["points"][-1]
    fc = c["feats"][("theirs", c["blocks"][[i for i, n in enumerate(c["blocks"]) if "encoder" in n][-1]])]
    with torch.no_grad():
        rt, st = theirs.transformer(
            pc[:lc].unsqueeze(0), pc[lc:].unsqueeze(0), fc[:lc].unsqueeze(0), fc[lc:].unsqueeze(0)
        )
        ro, so = ours.transformer(pc[:lc], pc[lc:], fc[:lc], fc[lc:])
    torch.testing.assert_close(ro, rt[0], **F64)
    torch.testing.assert_close(so, st[0], **F64)
    # the default interpolated embedding (cfg.coarse.embedding_table='inference', tol 1e-5 per term)
    tabled = (
        oaaformer.build_model(
            dataclasses.replace(c["cfg"], coarse=dataclasses.replace(c["cfg"].coarse, embedding_table="inference"))
        )
        .double()
        .eval()
    )
    tabled.load_state_dict(ours.state_dict())
    with torch.no_grad():
        rd, _ = tabled.transformer(pc[:lc], pc[lc:], fc[:lc], fc[lc:])
    err = float((rd - rt[0]).abs().max())
    assert 0 < err < 1e-3, err  # six layers amplify the 2e-5 embedding bound (measured ~1e-6)
    for key in ("ref_feats_c", "src_feats_c"):
        torch.testing.assert_close(c["out_ours"][key].double(), c["out_theirs"][key], **F32)


@pytest.mark.parametrize("preset", PRESETS)
def test_superpoint_correspondences_and_matching(cases, preset):
    c = cases(preset)
    ot, out, theirs = c["ot"], c["out_ours"], c["out_theirs"]
    matches = torch.stack([theirs["ref_node_corr_indices"], theirs["src_node_corr_indices"]], 1)
    assert torch.equal(out["coarse_matches"], matches)
    # Sinkhorn on the official inputs, float64 (its patches are padded to K, ours to the widest patch)
    # Its marginals are float32 even in a float64 model (torch.empty / .float() counts: norm =
    # -log(n) rounded to ~6e-8 relative, carried through 100 iterations), so the log-assignments
    # agree to a few 1e-6 relative (measured <= 1.4e-6), not 1e-12; masked entries (about -1e12)
    # carry no mass in either and are compared as such.
    scores, ref_masks, src_masks = ot["args"]
    with torch.no_grad():
        mine = c["ours"].optimal_transport(scores, ref_masks, src_masks)
    valid = torch.cat([ref_masks, ref_masks.new_ones(len(ref_masks), 1)], 1).unsqueeze(2) & torch.cat(
        [src_masks, src_masks.new_ones(len(src_masks), 1)], 1
    ).unsqueeze(1)
    torch.testing.assert_close(mine[valid], ot["out"][valid], rtol=5e-6, atol=1e-6)
    for t in (mine, ot["out"]):
        assert float(torch.cat([t[~valid], t.new_full((1,), -1e12)]).max()) < -1e11
    from oaaformer.models.oaaformer import _drop_padding

    kr, ks = out["ref_patch_idx"].shape[1], out["src_patch_idx"].shape[1]
    full = theirs["matching_scores"]
    pads = torch.cat([full[:, kr:-1].reshape(-1), full[:, :, ks:-1].reshape(-1), full.new_full((1,), -1e12)])
    assert float(pads.exp().max()) == 0  # its slots beyond our widest patch are pads
    # the model's own matrices (float64 model, our float64 marginals), valid entries, each patch in
    # a canonical point order: a patch lists its points by distance to the superpoint, and
    # equidistant points (a node that is the midpoint of its two points: ModelNet) come in either
    # order (its |a|^2 + |b|^2 - 2ab distances round differently from ours)
    mine = _canonical(
        out["matching_scores"].double(),
        out["ref_node_corr_knn_points"],
        out["src_node_corr_knn_points"],
        out["ref_node_corr_knn_masks"],
        out["src_node_corr_knn_masks"],
    )
    want = _canonical(
        _drop_padding(full, kr, ks),
        theirs["ref_node_corr_knn_points"][:, :kr],
        theirs["src_node_corr_knn_points"][:, :ks],
        theirs["ref_node_corr_knn_masks"][:, :kr],
        theirs["src_node_corr_knn_masks"][:, :ks],
    )
    assert torch.equal(mine[1], want[1])
    torch.testing.assert_close(mine[0][mine[1]], want[0][want[1]], rtol=5e-6, atol=1e-6)


def _canonical(scores, ref_pts, src_pts, ref_mask, src_mask):
    """``(M, K+1, L+1)`` scores with each patch's rows / columns sorted by (valid first, x, y, z),
    dustbins last; and the mask of valid entries in that order."""

    def order(pts, mask):
        o = torch.arange(pts.shape[1]).expand(pts.shape[0], -1)
        for axis in (2, 1, 0):
            o = o.gather(1, torch.sort(pts.double()[..., axis].gather(1, o), dim=1, stable=True)[1])
        return o.gather(1, torch.sort((~mask).gather(1, o).int(), dim=1, stable=True)[1])

    ro, so = order(ref_pts, ref_mask), order(src_pts, src_mask)
    m = scores.shape[0]
    ro = torch.cat([ro, ro.new_full((m, 1), scores.shape[1] - 1)], 1)
    so = torch.cat([so, so.new_full((m, 1), scores.shape[2] - 1)], 1)
    s = scores.gather(1, ro.unsqueeze(2).expand(-1, -1, scores.shape[2]))
    s = s.gather(2, so.unsqueeze(1).expand(-1, s.shape[1], -1))
    vr = torch.cat([ref_mask.gather(1, ro[:, :-1]), ref_mask.new_ones(m, 1)], 1)
    vs = torch.cat([src_mask.gather(1, so[:, :-1]), src_mask.new_ones(m, 1)], 1)
    return s, vr.unsqueeze(2) & vs.unsqueeze(1)


@pytest.mark.parametrize("preset", PRESETS)
def test_final_correspondences_transform_and_loss(cases, preset):
    c = cases(preset)
    out, theirs = c["out_ours"], c["out_theirs"]

    def rows(ref, src, score):
        a = torch.cat([ref.double(), src.double(), score.double().unsqueeze(1)], 1).numpy()
        return a[np.lexsort(a.T[::-1])]

    assert out["ref_corr_points"].shape == theirs["ref_corr_points"].shape
    np.testing.assert_allclose(
        rows(out["ref_corr_points"], out["src_corr_points"], out["corr_scores"]),
        rows(theirs["ref_corr_points"], theirs["src_corr_points"], theirs["corr_scores"]),
        rtol=0,
        atol=1e-5,
    )
    torch.testing.assert_close(out["transform"].double(), theirs["estimated_transform"].double(), **F32)
    lt, lo = c["loss_theirs"], c["loss_ours"]
    torch.testing.assert_close(lo["coarse"].double(), lt["c_loss"].double(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(lo["fine"].double(), lt["f_loss"].double(), rtol=1e-5, atol=1e-6)


def test_fixed_kernel_points_are_the_only_backbone_difference(cases):
    """Kernel points (docs/design.md, Design decisions): with the fixed table the first block
    differs from the official one; with the official block's kernel points in its buffer it is
    equal (float64)."""
    c = cases("3dmatch")
    data = c["data"]
    theirs = c["theirs"].backbone.encoder1_1
    cfg = dataclasses.replace(c["cfg"], backbone=dataclasses.replace(c["cfg"].backbone, kernel_points="fixed"))
    ours = oaaformer.build_model(cfg).double().backbone.encoder[0][0]
    state = {
        k[len("backbone.encoder.0.0.") :]: v
        for k, v in c["ours"].state_dict().items()
        if k.startswith("backbone.encoder.0.0.") and not k.endswith("kernel_points")
    }
    ours.load_state_dict(state, strict=True)
    args = (data["features"], data["points"][0], data["points"][0], data["neighbors"][0])
    with torch.no_grad():
        want = theirs(*args)
        fixed = ours(*args)
        assert (fixed - want).abs().max() > 1e-3
        ours.kpconv.kernel_points.copy_(theirs.KPConv.kernel_points)
        torch.testing.assert_close(ours(*args), want, **F64)

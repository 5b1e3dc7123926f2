"""collate(items, cfg) produces the batch contract of docs/design.md, checked against brute force."""

import numpy as np
import pytest
import torch

from oaaformer.config import load_config
from oaaformer.data import Collate, build_dataloader, collate
from oaaformer.data.formats import load_fragment

from ._helpers import brute_grid_subsample, brute_radius, offsets, sort_rows_per_cloud


def _pair(rng, n_src, n_ref, scene="s"):
    T = np.eye(4)
    T[:3, 3] = rng.normal(size=3)
    return dict(
        src_points=rng.uniform(-1, 1, (n_src, 3)).astype(np.float32),
        ref_points=torch.from_numpy(rng.uniform(-1, 1, (n_ref, 3)).astype(np.float64)),
        transform=T,
        scene=scene,
        overlap=0.5,
    )


def _check_contract(batch, items, cfg, level0_rows=None):
    B = len(items)
    L = cfg.backbone.num_stages
    v, r = cfg.backbone.init_voxel_size, cfg.backbone.init_radius
    limits = cfg.backbone.neighbor_limits or [0] * L
    assert batch["batch_size"] == B
    assert len(batch["points"]) == len(batch["lengths"]) == len(batch["neighbors"]) == L
    assert len(batch["subsampling"]) == len(batch["upsampling"]) == L - 1
    # level 0: [ref_1..ref_B, src_1..src_B], the input points unchanged
    clouds = [np.asarray(it["ref_points"], np.float32) for it in items] + [
        np.asarray(it["src_points"], np.float32) for it in items
    ]
    np.testing.assert_array_equal(batch["points"][0].numpy(), np.concatenate(clouds))
    np.testing.assert_array_equal(batch["lengths"][0].numpy(), [len(c) for c in clouds])
    assert batch["features"].shape == (len(batch["points"][0]), 1) and batch["features"].dtype == torch.float32
    assert bool((batch["features"] == 1).all())
    for l in range(L):
        pts, lens = batch["points"][l], batch["lengths"][l]
        assert pts.dtype == torch.float32 and lens.dtype == torch.int64 and lens.shape == (2 * B,)
        assert pts.shape == (int(lens.sum()), 3)
        if l > 0:
            ref, ref_len = brute_grid_subsample(
                batch["points"][l - 1].numpy(), batch["lengths"][l - 1].numpy(), v * 2**l
            )
            np.testing.assert_array_equal(lens.numpy(), ref_len)
            np.testing.assert_allclose(sort_rows_per_cloud(pts.numpy(), lens.numpy()), ref, atol=1e-6)
    P = [p.numpy() for p in batch["points"]]
    Ls = [x.numpy() for x in batch["lengths"]]
    for l in range(L):
        # level-0 queries may be checked on a row subset (real fragments: ~80k rows)
        rows = level0_rows if l == 0 and level0_rows is not None else slice(None)
        subset = level0_rows if l == 0 else None
        nb = batch["neighbors"][l]
        assert nb.dtype == torch.int64 and nb.shape[0] == len(P[l])
        assert int(nb.min()) >= 0 and int(nb.max()) <= len(P[l])  # pad value == n_l
        np.testing.assert_array_equal(
            nb.numpy()[rows], brute_radius(P[l], P[l], Ls[l], Ls[l], r * 2**l, limits[l], subset)
        )
        if l < L - 1:
            sub, up = batch["subsampling"][l], batch["upsampling"][l]
            assert sub.shape[0] == len(P[l + 1]) and up.shape[0] == len(P[l])
            assert int(sub.max()) <= len(P[l]) and int(up.max()) <= len(P[l + 1])
            np.testing.assert_array_equal(
                sub.numpy(), brute_radius(P[l + 1], P[l], Ls[l + 1], Ls[l], r * 2**l, limits[l])
            )
            np.testing.assert_array_equal(
                up.numpy()[rows], brute_radius(P[l], P[l + 1], Ls[l], Ls[l + 1], 2 * r * 2**l, limits[l + 1], subset)
            )
    # every real neighbour lies in the query's own cloud
    for l in range(L):
        o = offsets(Ls[l])
        cloud_of = np.repeat(np.arange(2 * B), Ls[l])
        nb = batch["neighbors"][l].numpy()
        valid = nb < len(P[l])
        assert (cloud_of[nb[valid]] == np.repeat(cloud_of, nb.shape[1]).reshape(nb.shape)[valid]).all()
        assert o[-1] == len(P[l])


def test_collate_two_pairs_contract():
    cfg = load_config("modelnet", "backbone.neighbor_limits=[24,20,18]")
    rng = np.random.default_rng(0)
    items = [_pair(rng, 717, 700, "a"), _pair(rng, 650, 717, "b")]
    batch = collate(items, cfg)
    _check_contract(batch, items, cfg)
    assert batch["transform"].shape == (2, 4, 4) and batch["transform"].dtype == torch.float32
    np.testing.assert_allclose(batch["transform"][1].numpy(), items[1]["transform"], atol=1e-6)
    assert [m["scene"] for m in batch["meta"]] == ["a", "b"]
    assert all(set(m) == {"scene", "overlap"} for m in batch["meta"])


def test_collate_single_pair_and_missing_transform():
    cfg = load_config("modelnet", "backbone.neighbor_limits=[30,30,30]")
    rng = np.random.default_rng(1)
    item = _pair(rng, 500, 600)
    batch = collate([item], cfg)
    _check_contract(batch, [item], cfg)
    assert batch["transform"].shape == (1, 4, 4)
    other = dict(_pair(rng, 400, 300))
    del other["transform"]
    batch = collate([item, other], cfg)
    assert "transform" not in batch and batch["batch_size"] == 2


def test_collate_uncalibrated_uses_histogram_bound():
    cfg = load_config("modelnet")
    assert cfg.backbone.neighbor_limits is None
    rng = np.random.default_rng(2)
    items = [_pair(rng, 717, 717)]
    batch = collate(items, cfg)
    assert max(nb.shape[1] for nb in batch["neighbors"]) <= 180
    unlimited = collate(items, load_config("modelnet", "backbone.neighbor_limits=[0,0,0]"))
    for a, b in zip(batch["neighbors"], unlimited["neighbors"]):
        assert torch.equal(a, b)


def test_collate_real_3dmatch_pairs(shared_data):
    """Two real fragment pairs with the 3DMatch preset and GeoTr's demo limits [38,36,36,38]."""
    cfg = load_config("3dmatch", "backbone.neighbor_limits=[38,36,36,38]")
    d = shared_data / "3dmatch" / "pairs"
    items = [
        dict(
            src_points=load_fragment(d / "regtr_redkitchen_0_5" / "cloud_bin_5.pth"),
            ref_points=load_fragment(d / "regtr_redkitchen_0_5" / "cloud_bin_0.pth"),
            transform=np.eye(4),
        ),
        dict(
            src_points=load_fragment(d / "predator_demo_redkitchen_21_34" / "cloud_bin_34.pth"),
            ref_points=load_fragment(d / "predator_demo_redkitchen_21_34" / "cloud_bin_21.pth"),
            transform=np.eye(4),
        ),
    ]
    batch = collate(items, cfg)
    assert batch["lengths"][0].tolist() == [18977, 25337, 19084, 14602]
    rows = np.sort(np.random.default_rng(0).choice(len(batch["points"][0]), 8000, replace=False))
    _check_contract(batch, items, cfg, level0_rows=rows)
    # coarse level: a few hundred superpoints per fragment (300-450 on the 3DMatch samples)
    assert all(100 < n < 1000 for n in batch["lengths"][-1].tolist())


class _Pairs(torch.utils.data.Dataset):
    def __init__(self, n):
        self.n = n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return _pair(np.random.default_rng(i), 300 + 10 * i, 320, scene=f"s{i}")


def test_dataloader_two_workers_matches_direct_collate():
    cfg = load_config("modelnet", "backbone.neighbor_limits=[20,20,20]")
    ds = _Pairs(6)
    loader = build_dataloader(ds, cfg, batch_size=2, num_workers=2)
    batches = list(loader)
    assert len(batches) == 3
    for k, batch in enumerate(batches):
        direct = collate([ds[2 * k], ds[2 * k + 1]], cfg)
        for key in ("points", "lengths", "neighbors", "subsampling", "upsampling"):
            assert all(torch.equal(a, b) for a, b in zip(batch[key], direct[key]))
        assert torch.equal(batch["transform"], direct["transform"])
        assert [m["scene"] for m in batch["meta"]] == [f"s{2 * k}", f"s{2 * k + 1}"]
    assert isinstance(Collate(cfg)([ds[0]]), dict)


@pytest.mark.parametrize(
    "items,match",
    [
        ([], "at least one pair"),
        ([dict(src_points=np.zeros((5, 3)))], "'ref_points'"),
        ([dict(src_points=np.zeros((5, 2)), ref_points=np.zeros((5, 3)))], r"\(N, 3\)"),
        ([dict(src_points=np.zeros((5, 3)), ref_points=np.zeros((5, 3)), transform=np.eye(3))], r"\(4, 4\)"),
    ],
)
def test_collate_bad_items(items, match):
    with pytest.raises(ValueError, match=match):
        collate(items, load_config("modelnet"))


def test_collate_bad_limits():
    cfg = load_config("modelnet", "backbone.neighbor_limits=[10,10]")
    with pytest.raises(ValueError, match="neighbor_limits expected 3"):
        collate([dict(src_points=np.zeros((5, 3)), ref_points=np.zeros((5, 3)))], cfg)

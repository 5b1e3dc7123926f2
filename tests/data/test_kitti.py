"""KittiOdometry: the pair walk on the real poses, and tiny trees in the official layout built from
synthetic scans of a synthetic world placed along the real sequence-00 trajectory."""

import pickle
import sys

import numpy as np
import pytest

from oaaformer.data import KittiOdometry
from oaaformer.data.formats import read_geotr_kitti_pkl, read_kitti_calib, read_kitti_poses, read_velodyne_bin
from oaaformer.data.kitti import SPLIT_SEQUENCES, kitti_pair_walk

from ._helpers import brute_grid_subsample, sort_rows_per_cloud

FRAMES = 24  # frames 0..23 of sequence 00: the walk gives (0 -> 11) and (12 -> 23)


@pytest.mark.parametrize("split", ["train", "val", "test"])
def test_pair_walk_reproduces_geotr_pairs(shared_data, split):
    """The D3Feat/Predator walk on the official poses lists exactly GeoTr's pairs (1358/180/555)."""
    meta = read_geotr_kitti_pkl(shared_data / f"kitti/metadata/geotransformer/{split}.pkl")
    expected = sorted((r["seq"], r["src_frame"], r["ref_frame"]) for r in meta)
    walked = []
    for seq in SPLIT_SEQUENCES[split]:
        P = read_kitti_poses(shared_data / f"kitti/metadata/poses/{seq:02d}.txt")
        walked += [(seq, a, b) for a, b in kitti_pair_walk(P[:, :3, 3], range(len(P)))]
    if split == "test":
        walked.remove((8, 15, 58))
    assert sorted(walked) == expected


def test_pair_walk_hand_case():
    pos = np.zeros((40, 3))
    pos[:, 2] = np.arange(40) * 1.5  # 1.5 m per frame: > 10 m first at +7 frames
    assert kitti_pair_walk(pos, range(40)) == [(0, 6), (7, 13), (14, 20), (21, 27), (28, 34)]
    assert kitti_pair_walk(pos, [0, 1, 2, 3]) == []  # partner 6 missing: advance, nothing found
    assert kitti_pair_walk(pos, [], 10) == []


def _world(poses, rng):
    """Ground, two walls and boxes along the camera trajectory (camera-0 world frame: y down)."""
    z0, z1 = poses[:FRAMES, 2, 3].min() - 20, poses[:FRAMES, 2, 3].max() + 20
    x0, x1 = poses[:FRAMES, 0, 3].min() - 9, poses[:FRAMES, 0, 3].max() + 9
    n = 9000
    ground = np.stack([rng.uniform(x0, x1, n), rng.normal(1.7, 0.02, n), rng.uniform(z0, z1, n)], 1)
    walls = []
    for x in (x0, x1):
        m = 3000
        walls.append(np.stack([x + rng.normal(0, 0.02, m), rng.uniform(-3, 1.7, m), rng.uniform(z0, z1, m)], 1))
    boxes = []
    for _ in range(25):
        c = np.array([rng.uniform(x0 + 2, x1 - 2), rng.uniform(0, 1.2), rng.uniform(z0, z1)])
        s = rng.uniform(0.4, 1.5, 3)
        p = rng.uniform(-1, 1, (300, 3))
        ax = rng.integers(0, 3, 300)
        p[np.arange(300), ax] = np.sign(p[np.arange(300), ax])  # on the box faces
        boxes.append(c + p * s)
    return np.concatenate([ground] + walls + boxes)


def _scan(world, pose, tr, max_range=30.0):
    """(indices of the visible world points, their velodyne coordinates Tr^-1 P^-1 w)."""
    idx = np.flatnonzero(np.linalg.norm(world - pose[:3, 3], axis=1) < max_range)
    w = np.c_[world[idx], np.ones(len(idx))]
    velo = (np.linalg.inv(tr) @ np.linalg.inv(pose) @ w.T).T[:, :3]
    return idx, velo


def make_kitti_tree(shared, root, perturb=None, seed=0):
    """<root>/sequences/00/{velodyne/NNNNNN.bin, calib.txt} + <root>/poses/00.txt (real files).
    ``perturb`` (4,4) is applied to the true pose of frames 11 and 23 (the refs), so that the poses
    file is slightly wrong for them and only ICP recovers the truth."""
    rng = np.random.default_rng(seed)
    poses = read_kitti_poses(shared / "kitti/metadata/poses/00.txt")
    tr = read_kitti_calib(shared / "kitti/metadata/calib/00_calib.txt")["Tr"]
    (root / "sequences/00/velodyne").mkdir(parents=True)
    (root / "poses").mkdir()
    (root / "poses/00.txt").symlink_to(shared / "kitti/metadata/poses/00.txt")
    (root / "sequences/00/calib.txt").symlink_to(shared / "kitti/metadata/calib/00_calib.txt")
    world = _world(poses, rng)
    scans = {}
    for f in range(FRAMES):
        pose = poses[f] @ perturb if perturb is not None and f in (11, 23) else poses[f]
        idx, velo = _scan(world, pose, tr)
        scans[f] = (idx, velo, pose)
        rec = np.c_[velo, rng.random(len(velo))].astype("<f4")
        rec.tofile(root / f"sequences/00/velodyne/{f:06d}.bin")
    return dict(world=world, poses=poses, tr=tr, scans=scans)


def _common_residual(T, scans, src, ref):
    """max |T src_velo - ref_velo| over the world points seen by both scans (float32 files)."""
    si, sv, _ = scans[src]
    ri, rv, _ = scans[ref]
    common, a, b = np.intersect1d(si, ri, return_indices=True)
    assert len(common) > 1000
    sv, rv = sv.astype(np.float32).astype(np.float64), rv.astype(np.float32).astype(np.float64)
    return np.abs(sv[a] @ T[:3, :3].T + T[:3, 3] - rv[b]).max()


def test_raw_poses_composed_src_onto_ref(shared_data, tmp_path):
    tree = make_kitti_tree(shared_data, tmp_path / "kitti")
    ds = KittiOdometry(tmp_path / "kitti", "train", sequences=[0], refine="none", calibration="file", augment=False)
    assert [(it["src_frame"], it["ref_frame"]) for it in (ds[0], ds[1])] == [(0, 11), (12, 23)]
    for k in range(2):
        it = ds[k]
        assert it["seq_id"] == 0 and it["src_frame"] < it["ref_frame"]
        assert _common_residual(it["transform"], tree["scans"], it["src_frame"], it["ref_frame"]) < 1e-4
        # the opposite composition does not align the scans
        assert _common_residual(np.linalg.inv(it["transform"]), tree["scans"], it["src_frame"], it["ref_frame"]) > 1.0
    # the fixed D3Feat/Predator Tr differs from sequence 00's calib.txt by ~0.4 deg
    fixed = KittiOdometry(tmp_path / "kitti", "train", sequences=[0], refine="none")
    assert 0.005 < _common_residual(fixed.pairs[0]["transform"], tree["scans"], 0, 11) < 0.5


def test_items_are_voxelised_raw_scans(shared_data, tmp_path):
    make_kitti_tree(shared_data, tmp_path / "kitti")
    ds = KittiOdometry(tmp_path / "kitti", "val", sequences=[0], refine="none", calibration="file")
    assert ds.point_limit is None and not ds.augment
    it = ds[1]
    raw = read_velodyne_bin(tmp_path / "kitti/sequences/00/velodyne/000023.bin")
    ref, n = brute_grid_subsample(raw, [len(raw)], 0.3)
    assert it["ref_points"].shape == (n[0], 3) and it["ref_points"].dtype == np.float32
    np.testing.assert_allclose(sort_rows_per_cloud(it["ref_points"], n), ref, atol=1e-5)


@pytest.mark.open3d
def test_icp_refinement_cached_and_reused(shared_data, tmp_path, monkeypatch):
    a = np.radians(0.3)
    D = np.eye(4)
    D[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    D[:3, 3] = [0.08, -0.03, 0.1]
    tree = make_kitti_tree(shared_data, tmp_path / "kitti", perturb=D)
    root = tmp_path / "kitti"
    raw = KittiOdometry(root, "train", sequences=[0], refine="none", calibration="file")
    cache = tmp_path / "cache/icp.pkl"
    ds = KittiOdometry(root, "train", sequences=[0], calibration="file", cache_path=cache)
    assert cache.is_file()
    for k in range(2):
        s, r = ds.pairs[k]["src_frame"], ds.pairs[k]["ref_frame"]
        err_raw = _common_residual(raw.pairs[k]["transform"], tree["scans"], s, r)
        err_icp = _common_residual(ds.pairs[k]["transform"], tree["scans"], s, r)
        assert err_raw > 0.1 and err_icp < 0.01, (err_raw, err_icp)
    # the cache is a GeoTr metadata pkl (ref = later frame0, src = earlier frame1)
    stored = pickle.loads(cache.read_bytes())
    assert [(d["seq_id"], d["frame0"], d["frame1"]) for d in stored] == [(0, 11, 0), (0, 23, 12)]
    np.testing.assert_array_equal(stored[0]["transform"], ds.pairs[0]["transform"])
    # a second build reads the cache and never runs ICP
    import oaaformer.data.kitti as kitti_mod

    monkeypatch.setattr(kitti_mod, "icp_refine", lambda *a, **k: pytest.fail("ICP ran again"))
    again = KittiOdometry(root, "train", sequences=[0], calibration="file", cache_path=cache)
    np.testing.assert_array_equal(again.pairs[1]["transform"], ds.pairs[1]["transform"])


def test_icp_cache_without_open3d_names_the_extra(shared_data, tmp_path, monkeypatch):
    from oaaformer.errors import MissingExtraError

    make_kitti_tree(shared_data, tmp_path / "kitti")
    monkeypatch.setitem(sys.modules, "open3d", None)
    import oaaformer.data.kitti as kitti_mod

    monkeypatch.setattr(kitti_mod, "read_velodyne_bin", lambda *a: pytest.fail("a scan was read"))
    with pytest.raises(
        MissingExtraError,
        match=r"^the KITTI ICP ground-truth cache .*refine='none' uses the raw "
        r"poses\) needs Open3D, which is not installed: pip install "
        r'"oaaformer\[open3d\]"$',
    ):
        KittiOdometry(tmp_path / "kitti", "train", sequences=[0], calibration="file", cache_path=tmp_path / "c.pkl")
    assert not (tmp_path / "c.pkl").exists()
    # the raw poses need no Open3D
    assert len(KittiOdometry(tmp_path / "kitti", "train", sequences=[0], refine="none", calibration="file"))


def test_geotr_metadata_preferred(shared_data, tmp_path):
    make_kitti_tree(shared_data, tmp_path / "kitti")
    root = tmp_path / "kitti"
    (root / "metadata").mkdir()
    (root / "metadata/train.pkl").symlink_to(shared_data / "kitti/metadata/geotransformer/train.pkl")
    real = read_geotr_kitti_pkl(shared_data / "kitti/metadata/geotransformer/train.pkl")
    ds = KittiOdometry(root, "train", augment=False, point_limit=None)
    assert len(ds) == 1358 and ds.metadata_file == root / "metadata/train.pkl"
    item = ds[0]  # seq 0: src frame 0 -> ref frame 11; scans from the raw .bin files
    assert (item["seq_id"], item["src_frame"], item["ref_frame"]) == (0, 0, 11)
    np.testing.assert_array_equal(item["transform"], real[0]["transform"])
    # a pre-voxelised downsampled/XX/NNNNNN.npy (GeoTr's pcd0 path) is used when present
    (root / "downsampled/00").mkdir(parents=True)
    pts = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    np.save(root / "downsampled/00/000011.npy", pts)
    np.testing.assert_array_equal(ds[0]["ref_points"], pts)
    assert len(KittiOdometry(root, "train", sequences=[1])) == sum(r["seq"] == 1 for r in real)


def test_train_augmentation_and_point_limit(shared_data, tmp_path):
    make_kitti_tree(shared_data, tmp_path / "kitti")
    ds = KittiOdometry(tmp_path / "kitti", "train", sequences=[0], refine="none", calibration="file", point_limit=500)
    it1, it2 = ds[0], ds[0]
    assert len(it1["src_points"]) == len(it1["ref_points"]) == 500
    assert not np.allclose(it1["transform"], it2["transform"])
    R = it1["transform"][:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3) * (R @ R.T)[0, 0], atol=1e-6)  # scaled rotation-free R
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-6)


def test_bad_inputs(shared_data, tmp_path):
    with pytest.raises(FileNotFoundError, match="expected the dataset root .*nowhere"):
        KittiOdometry(tmp_path / "nowhere", "train")
    make_kitti_tree(shared_data, tmp_path / "kitti")
    root = tmp_path / "kitti"
    with pytest.raises(FileNotFoundError, match=rf"expected the scans of sequence 06 in {root}/sequences/06/velodyne"):
        KittiOdometry(root, "val", refine="none")
    (root / "poses/00.txt").unlink()
    with pytest.raises(FileNotFoundError, match=rf"expected a KITTI poses file at {root}/poses/00.txt"):
        KittiOdometry(root, "train", sequences=[0], refine="none")
    (root / "poses/00.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 3 + "1 0 0\n")
    with pytest.raises(ValueError, match=rf"{root}/poses/00.txt:4: expected 12 finite numbers"):
        KittiOdometry(root, "train", sequences=[0], refine="none")
    (root / "poses/00.txt").unlink()
    (root / "poses/00.txt").symlink_to(shared_data / "kitti/metadata/poses/00.txt")
    ds = KittiOdometry(root, "train", sequences=[0], refine="none")
    (root / "sequences/00/velodyne/000011.bin").unlink()
    with pytest.raises(FileNotFoundError, match=r"expected .*000011.npy \(voxelised scan\) or .*velodyne/000011.bin"):
        ds[0]
    with pytest.raises(ValueError, match="split expected one of"):
        KittiOdometry(root, "training")

"""ThreeDMatch on the real fragments and benchmark files, arranged in the GeoTr / Predator layouts."""

import json
import pickle
import warnings

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from oaaformer.config import load_config
from oaaformer.data import ThreeDMatch, build_dataloader
from oaaformer.data.threedmatch import unrotate_transform

KITCHEN = "7-scenes-redkitchen"
HOME_MD = "sun3d-home_md-home_md_scan9_2012_sep_30"
PAIRS = {  # pair dir -> (ref frame, src frame, benchmark)
    "regtr_redkitchen_0_5": (0, 5, "3DMatch"),
    "predator_demo_redkitchen_21_34": (21, 34, "3DLoMatch"),
}


def _link_fragments(shared, dest):
    dest.mkdir(parents=True, exist_ok=True)
    for name in PAIRS:
        for f in (shared / "3dmatch/pairs" / name).glob("*.pth"):
            (dest / f.name).symlink_to(f)


def make_geotr_tree(shared, root, geotr_variant=True):
    """<root>/data/test/<scene>/cloud_bin_<i>.pth + <root>/metadata/benchmarks/<bm>/<scene>/*, with
    GeoTr's gt.info copy for home_md when ``geotr_variant`` (as GeoTr ships it)."""
    _link_fragments(shared, root / "data/test" / KITCHEN)
    for bm in ("3DMatch", "3DLoMatch"):
        for scene_dir in sorted((shared / "3dmatch/benchmarks" / bm).iterdir()):
            dst = root / "metadata/benchmarks" / bm / scene_dir.name
            dst.mkdir(parents=True)
            for f in scene_dir.iterdir():
                variant = shared / "3dmatch/benchmarks_geotransformer_variant" / bm / scene_dir.name / f.name
                (dst / f.name).symlink_to(variant if geotr_variant and variant.is_file() else f)
    return root


@pytest.fixture
def geotr_root(shared_data, tmp_path):
    return make_geotr_tree(shared_data, tmp_path / "3DMatch")


def _gt(shared, name):
    return json.loads((shared / "3dmatch/pairs" / name / "gt.json").read_text())


def _frac_within(src, ref, T, r=0.05):
    moved = np.asarray(src, np.float64) @ T[:3, :3].T + T[:3, 3]
    return float(np.mean(cKDTree(np.asarray(ref, np.float64)).query(moved)[0] < r))


@pytest.mark.parametrize("name", sorted(PAIRS))
def test_test_split_returns_recorded_ground_truth(shared_data, geotr_root, name):
    ref_frame, src_frame, bm = PAIRS[name]
    g = _gt(shared_data, name)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the GeoTr gt.info copy has no zero matrix
        ds = ThreeDMatch(geotr_root, split="test", benchmark=bm)
    assert len(ds) == {"3DMatch": 1623, "3DLoMatch": 1781}[bm]
    item = ds[ds.index_of(KITCHEN, ref_frame, src_frame)]
    assert item["scene"] == g["scene"] and item["ref_frame"] == ref_frame and item["src_frame"] == src_frame
    np.testing.assert_allclose(item["transform"], g["T_source_to_target"], atol=1e-6)
    assert item["transform"].dtype == np.float64 and item["transform"].shape == (4, 4)
    assert item["overlap"] == pytest.approx(g["overlap"]["gt_overlap_log"], abs=1e-4)
    np.testing.assert_allclose(item["info"], g["info_matrix_6x6_gt_info"], rtol=1e-7)
    assert item["src_points"].shape == (g["source"]["num_points"], 3)
    assert item["ref_points"].shape == (g["target"]["num_points"], 3)
    assert item["src_points"].dtype == item["ref_points"].dtype == np.float32
    raw = torch.load(shared_data / "3dmatch/pairs" / name / g["source"]["file"], weights_only=False)
    np.testing.assert_array_equal(item["src_points"], np.asarray(raw, np.float32))  # no limit at test time
    assert item["consecutive"] is False and item["num_fragments"] == 60
    # the GT aligns the real clouds as recorded in the README's sanity check
    frac = _frac_within(item["src_points"], item["ref_points"], item["transform"])
    assert frac == pytest.approx(g["sanity_check"]["frac_source_within_5cm_of_target_after_T"], abs=2e-3)


def test_predator_copy_zero_info_warns(shared_data, tmp_path):
    root = make_geotr_tree(shared_data, tmp_path / "pred", geotr_variant=False)
    with pytest.warns(UserWarning, match=r"Sigma_00 = 0 for pairs \[\(23, 25\)\].*GeoTransformer's copy"):
        ds = ThreeDMatch(root, split="test", benchmark="3DLoMatch")
    k = ds.index_of(HOME_MD, 23, 25)
    assert not ds.pairs[k]["info"].any()
    geo = ThreeDMatch(make_geotr_tree(shared_data, tmp_path / "geo"), split="test", benchmark="3DLoMatch")
    assert geo.pairs[k]["info"][0, 0] == 2.0


def test_rotated_benchmark_reproducible_and_consistent(shared_data, geotr_root):
    plain = ThreeDMatch(geotr_root, split="test")
    rot_a = ThreeDMatch(geotr_root, split="test", rotated=True)
    rot_b = ThreeDMatch(geotr_root, split="test", rotated=True)
    k = plain.index_of(KITCHEN, 0, 5)
    p, a, b = plain[k], rot_a[k], rot_b[k]
    for key in ("src_points", "ref_points", "transform", "ref_rotation", "src_rotation"):
        np.testing.assert_array_equal(a[key], b[key])  # reproducible
    for R in (a["ref_rotation"], a["src_rotation"]):
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.abs(a["ref_rotation"] - a["src_rotation"]).max() > 0.1  # independent per fragment
    np.testing.assert_allclose(a["ref_points"], p["ref_points"] @ a["ref_rotation"].T, atol=1e-5)
    np.testing.assert_allclose(a["src_points"], p["src_points"] @ a["src_rotation"].T, atol=1e-5)
    np.testing.assert_allclose(a["transform_benchmark"], p["transform"], atol=0)
    np.testing.assert_allclose(
        unrotate_transform(a["transform"], a["ref_rotation"], a["src_rotation"]), p["transform"], atol=1e-12
    )
    # the rotated GT still aligns the rotated clouds as well as the original GT did
    assert _frac_within(a["src_points"], a["ref_points"], a["transform"]) == pytest.approx(
        _frac_within(p["src_points"], p["ref_points"], p["transform"]), abs=2e-3
    )
    other = ThreeDMatch(geotr_root, split="test", rotated=True, rotation_seed=1)[k]
    assert np.abs(other["ref_rotation"] - a["ref_rotation"]).max() > 0.1
    np.testing.assert_array_equal(rot_a.pair_rotations(k)[1], a["src_rotation"])
    assert np.abs(rot_a.pair_rotations(k + 1)[0] - a["ref_rotation"]).max() > 0.1  # seeded by pair index


def _write_train_pkls(shared, root):
    """A 2-pair training list in both pkl formats, fragments under data/train/<scene>/."""
    _link_fragments(shared, root / "data/train" / KITCHEN)
    recs = []
    for name, (i, j, _) in PAIRS.items():
        T = np.asarray(_gt(shared, name)["T_source_to_target"])
        recs.append(
            dict(
                scene_name=KITCHEN,
                frag_id0=i,
                frag_id1=j,
                pcd0=f"train/{KITCHEN}/cloud_bin_{i}.pth",
                pcd1=f"train/{KITCHEN}/cloud_bin_{j}.pth",
                rotation=T[:3, :3],
                translation=T[:3, 3],
                overlap=0.5,
            )
        )
    (root / "metadata").mkdir(parents=True, exist_ok=True)
    (root / "metadata/train.pkl").write_bytes(pickle.dumps(recs))
    pred = dict(
        src=[r["pcd1"] for r in recs],
        tgt=[r["pcd0"] for r in recs],
        rot=[r["rotation"] for r in recs],
        trans=[r["translation"][:, None] for r in recs],
        overlap=[0.4, 0.2],
    )
    (root / "predator_meta").mkdir()
    (root / "predator_meta/train_info.pkl").write_bytes(pickle.dumps(pred))
    return recs


def test_train_split_geotr_and_predator_pkl(shared_data, tmp_path):
    root = tmp_path / "3DMatch"
    recs = _write_train_pkls(shared_data, root)
    geo = ThreeDMatch(root, split="train", augment=False, point_limit=None)
    pred = ThreeDMatch(
        None,
        split="train",
        data_dir=root / "data",
        metadata_dir=root / "predator_meta",
        augment=False,
        point_limit=None,
    )
    assert len(geo) == len(pred) == 2
    for k in range(2):
        a, b = geo[k], pred[k]
        np.testing.assert_array_equal(a["src_points"], b["src_points"])
        np.testing.assert_allclose(a["transform"][:3, :3], recs[k]["rotation"])
        np.testing.assert_array_equal(a["transform"], b["transform"])
    assert geo[0]["overlap"] == 0.5 and pred[0]["overlap"] == 0.4 and "info" not in geo[0]


def test_train_augmentation_keeps_ground_truth_consistent(shared_data, tmp_path):
    root = tmp_path / "3DMatch"
    _write_train_pkls(shared_data, root)
    ds = ThreeDMatch(root, split="train", point_limit=8000)  # augment defaults to True on train
    plain = ThreeDMatch(root, split="train", augment=False, point_limit=None)[0]
    base = _frac_within(plain["src_points"], plain["ref_points"], plain["transform"])
    items = [ds[0] for _ in range(3)]
    assert all(len(it["src_points"]) == len(it["ref_points"]) == 8000 for it in items)
    assert not np.allclose(items[0]["transform"], items[1]["transform"])  # a new draw per read
    for it in items:
        assert not np.allclose(it["transform"], plain["transform"])
        # a rotation on either side keeps the singular values of the (nearly orthonormal) gt.log R
        np.testing.assert_allclose(
            np.linalg.svd(it["transform"][:3, :3])[1], np.linalg.svd(plain["transform"][:3, :3])[1], atol=1e-9
        )
        # random subset + 5 mm noise: the alignment quality of the GT is unchanged
        assert _frac_within(it["src_points"], it["ref_points"], it["transform"]) == pytest.approx(base, abs=0.04)


def test_dataloader_two_workers_real_fragments(shared_data, geotr_root):
    ds = ThreeDMatch(geotr_root, split="test")
    sub = torch.utils.data.Subset(ds, [ds.index_of(KITCHEN, 0, 5), ds.index_of(KITCHEN, 0, 5)])
    cfg = load_config("3dmatch", "backbone.neighbor_limits=[38,36,36,38]")
    batches = list(build_dataloader(sub, cfg, batch_size=2, num_workers=2))
    assert len(batches) == 1
    b = batches[0]
    assert b["batch_size"] == 2 and b["transform"].shape == (2, 4, 4)
    assert b["lengths"][0].tolist() == [18977, 18977, 19084, 19084]
    assert [m["src_frame"] for m in b["meta"]] == [5, 5] and b["meta"][0]["info"].shape == (6, 6)
    assert [nb.shape[1] for nb in b["neighbors"]] == [38, 36, 36, 38]


# ------------------------------------------------------------------------------------------ bad input


def test_missing_root_and_metadata(shared_data, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"expected the dataset root .*nowhere"):
        ThreeDMatch(tmp_path / "nowhere", split="test")
    (tmp_path / "r/data").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=r"expected metadata_dir .*r/metadata"):
        ThreeDMatch(tmp_path / "r", split="test")
    (tmp_path / "r/metadata").mkdir()
    with pytest.raises(FileNotFoundError, match=r"expected the 3DMatch benchmark folder .*metadata/benchmarks/3DMatch"):
        ThreeDMatch(tmp_path / "r", split="test")
    with pytest.raises(FileNotFoundError, match=r"expected the train pair list at .*train.pkl .*train_info.pkl"):
        ThreeDMatch(tmp_path / "r", split="train")
    with pytest.raises(ValueError, match="split expected one of"):
        ThreeDMatch(tmp_path / "r", split="testing")


def test_missing_and_corrupt_fragment(shared_data, geotr_root):
    ds = ThreeDMatch(geotr_root, split="test")
    k = ds.index_of(KITCHEN, 0, 1)
    expected = geotr_root / "data/test" / KITCHEN / "cloud_bin_1.pth"
    with pytest.raises(FileNotFoundError, match=rf"expected {expected} \(source fragment"):
        ds[k]
    expected.write_bytes(b"corrupt")
    with pytest.raises(ValueError, match=rf"{expected} is corrupt"):
        ds[k]


def test_val_split_real_pkl_missing_fragments(shared_data, tmp_path):
    root = tmp_path / "3DMatch"
    (root / "data").mkdir(parents=True)
    (root / "metadata").mkdir()
    (root / "metadata/val.pkl").symlink_to(shared_data / "3dmatch/metadata/geotransformer/val.pkl")
    ds = ThreeDMatch(root, split="val")
    assert len(ds) == 1331 and ds.point_limit is None and not ds.augment
    r = ds.pairs[0]
    with pytest.raises(
        FileNotFoundError, match=rf"expected {root}/data/train/{r['scene']}/cloud_bin_{r['ref_frame']}.pth"
    ):
        ds[0]


def test_bad_gt_log_line_at_build(shared_data, geotr_root):
    log = geotr_root / "metadata/benchmarks/3DMatch" / KITCHEN / "gt.log"
    lines = log.read_text().splitlines()
    log.unlink()
    lines[2] = "0.1 0.2"
    log.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=rf"{log}:3: expected 4 finite numbers"):
        ThreeDMatch(geotr_root, split="test")


def test_augmentation_streams_differ_across_workers(shared_data, tmp_path):
    """Forked DataLoader workers must not replay the same augmentation (a classic numpy-seed bug)."""
    root = tmp_path / "3DMatch"
    _write_train_pkls(shared_data, root)
    ds = ThreeDMatch(root, split="train", point_limit=2000)
    same = torch.utils.data.Subset(ds, [0, 0, 0, 0])
    cfg = load_config("3dmatch", "backbone.neighbor_limits=[20,20,20,20]")
    Ts = [b["transform"][0] for b in build_dataloader(same, cfg, batch_size=1, num_workers=2)]
    assert len(Ts) == 4
    assert all(not torch.allclose(Ts[i], Ts[j]) for i in range(4) for j in range(i + 1, 4))


def test_set_epoch_makes_augmentation_reproducible_and_fresh_per_epoch(shared_data, tmp_path):
    root = tmp_path / "3DMatch"
    _write_train_pkls(shared_data, root)
    ds = ThreeDMatch(root, split="train", point_limit=4000)
    ds.set_epoch(3)
    a, b = ds[0], ds[0]  # same (seed, epoch, index): identical draws, whatever the call count
    np.testing.assert_array_equal(a["transform"], b["transform"])
    np.testing.assert_array_equal(a["src_points"], b["src_points"])
    ds.set_epoch(4)
    c = ds[0]
    assert not np.allclose(a["transform"], c["transform"])

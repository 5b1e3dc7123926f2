"""3DMatch train/val pairs from fragment poses, checked against the real gt.log / gt_overlap.log."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from oaaformer.config import load_config
from oaaformer.data import ThreeDMatch, build_dataset
from oaaformer.data.formats import load_fragment, read_gt_log, read_gt_overlap
from oaaformer.data.threedmatch_pairs import (
    OVERLAP_RADIUS,
    read_fragment_pose,
    read_scene_list,
    scene_fragments,
    scene_pairs,
)

LAB = "sun3d-mit_lab_hj-lab_hj_tea_nov_2_2012_scan1_erika"  # 38 fragments: the cheapest scene
KITCHEN = "7-scenes-redkitchen"
HOTEL = "sun3d-hotel_umd-maryland_hotel1"
# gt_overlap.log vs the pose-derived overlap on the 2.5 cm fragments: MAE 0.005, max 0.06 over the
# 7150 pairs of the five scenes (module docstring); the bounds below leave a little room
MAX_ABS_ERR, MEAN_ABS_ERR = 0.07, 0.01


def _scenes(shared):
    root = shared / "3dmatch/test"
    if not root.is_dir():
        pytest.skip(f"3DMatch test fragments not found at {root}")
    return sorted(p.name for p in root.iterdir() if p.is_dir())


@pytest.fixture(scope="session")
def pair_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("pair_cache")


@pytest.fixture(scope="session")
def lab_pairs(shared_data, pair_cache):
    if LAB not in _scenes(shared_data):
        pytest.skip(f"{LAB} not in the shared data")
    return scene_pairs(shared_data / "3dmatch/test" / LAB, cache_dir=pair_cache)


def test_pose_gt_equals_every_gt_log_entry(shared_data):
    scenes = _scenes(shared_data)
    checked = 0
    for scene in scenes:
        pairs = {
            (p["ref_frame"], p["src_frame"]): p
            for p in scene_pairs(shared_data / "3dmatch/test" / scene, overlaps=False)
        }
        have = set(scene_fragments(shared_data / "3dmatch/test" / scene))
        for bm in ("3DMatch", "3DLoMatch"):
            log = read_gt_log(shared_data / "3dmatch/benchmarks" / bm / scene / "gt.log")
            for (i, j), T in zip(log.pairs, log.matrices):
                if i in have and j in have:
                    assert (i, j) in pairs, f"{scene} {bm} pair {i} {j} missing"
                    np.testing.assert_allclose(pairs[(i, j)]["transform"], T, atol=1e-6, rtol=0)
                    checked += 1
    if len(scenes) == 5:
        assert checked == 1052 + 1136


def test_pose_gt_aligns_the_clouds(shared_data):
    """Independent of gt.log: the pose-derived T brings a real pair into contact (nearest neighbours)."""
    d = shared_data / "3dmatch/test" / KITCHEN
    if not d.is_dir():
        pytest.skip(f"{d} not found")
    T = np.linalg.inv(read_fragment_pose(d / "cloud_bin_0.info.txt")) @ read_fragment_pose(d / "cloud_bin_5.info.txt")
    ref = load_fragment(d / "cloud_bin_0.pth").astype(np.float64)
    src = load_fragment(d / "cloud_bin_5.pth").astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    near = np.mean(cKDTree(ref).query(src)[0] < 0.05)
    assert near > 0.4  # gt.json sanity check: 0.473 (0.102 with the identity)


def _brute_overlap(ref_world, src_world, r):
    """float64 brute force over all point pairs (chunked): fraction of ref with a src point within r."""
    hit = np.zeros(len(ref_world), bool)
    for a in range(0, len(ref_world), 2048):
        d2 = ((ref_world[a : a + 2048, None, :] - src_world[None, :, :]) ** 2).sum(-1)
        hit[a : a + 2048] = (d2 <= r * r).any(1)
    return hit.mean()


def test_overlap_matches_gt_overlap_log(shared_data, lab_pairs):
    pp, ov = read_gt_overlap(shared_data / "3dmatch/benchmarks/3DMatch" / LAB / "gt_overlap.log")
    ref = {(int(a), int(b)): float(v) for (a, b), v in zip(pp, ov)}
    err = np.array([p["overlap"] - ref[(p["ref_frame"], p["src_frame"])] for p in lab_pairs])
    assert len(err) == len(ref) == 703  # every listed pair (all 38 fragments present)
    assert np.abs(err).max() < MAX_ABS_ERR and np.abs(err).mean() < MEAN_ABS_ERR


def test_overlap_against_brute_force(shared_data, lab_pairs):
    """pair_overlap (KD-tree, box pruning) equals a float64 brute force on the same points, and the
    cached full-cloud value agrees with the subset estimate to its binomial error."""
    from oaaformer.data.threedmatch_pairs import pair_overlap

    d = shared_data / "3dmatch/test" / LAB
    by = {(p["ref_frame"], p["src_frame"]): p["overlap"] for p in lab_pairs}
    rng = np.random.default_rng(0)
    for i, j in [(0, 5), (3, 20)]:
        w = []
        for k in (i, j):
            P = read_fragment_pose(d / f"cloud_bin_{k}.info.txt")
            w.append(load_fragment(d / f"cloud_bin_{k}.pth").astype(np.float64) @ P[:3, :3].T + P[:3, 3])
        sub = w[0][rng.choice(len(w[0]), 1000, replace=False)]
        expect = _brute_overlap(sub, w[1], OVERLAP_RADIUS)
        assert pair_overlap(sub, w[1]) == pytest.approx(expect, abs=1e-12)
        assert abs(by[(i, j)] - expect) < 0.06  # 1000-point estimate: 3.8 sigma at p = 0.5


def test_cache_is_reused_and_keyed_by_files(shared_data, pair_cache, lab_pairs, tmp_path, monkeypatch):
    import oaaformer.data.threedmatch_pairs as tp

    called = []
    monkeypatch.setattr(tp, "pair_overlap", lambda *a, **k: called.append(1) or 0.0)
    again = scene_pairs(shared_data / "3dmatch/test" / LAB, cache_dir=pair_cache)
    assert not called and [p["overlap"] for p in again] == pytest.approx([p["overlap"] for p in lab_pairs], abs=1e-6)
    # a changed fragment file (new mtime) is a new key: recomputed
    scene = tmp_path / "test" / LAB
    scene.mkdir(parents=True)
    for k in (0, 1):
        for ext in (".pth", ".info.txt"):
            (scene / f"cloud_bin_{k}{ext}").write_bytes(
                (shared_data / "3dmatch/test" / LAB / f"cloud_bin_{k}{ext}").read_bytes()
            )
    scene_pairs(scene, cache_dir=tmp_path / "c")
    assert len(called) == 1
    scene_pairs(scene, cache_dir=tmp_path / "c")
    assert len(called) == 1
    import os

    os.utime(scene / "cloud_bin_1.pth", ns=(1, 1))
    scene_pairs(scene, cache_dir=tmp_path / "c")
    assert len(called) == 2


def _cfg(root, *extra, cache=None):
    sets = [f"data.root={root}"] + ([f"data.pair_cache_dir={cache}"] if cache else []) + list(extra)
    return load_config("3dmatch", *sets)


def test_train_and_val_scenes_select_exactly_those(shared_data, pair_cache, lab_pairs):
    scenes = _scenes(shared_data)
    if HOTEL not in scenes:
        pytest.skip(f"{HOTEL} not in the shared data")
    cfg = _cfg(shared_data / "3dmatch", f"data.train_scenes=[{LAB}]", f"data.val_scenes=[{HOTEL}]", cache=pair_cache)
    train, val = build_dataset(cfg, "train"), build_dataset(cfg, "val")
    assert {r["scene"] for r in train.pairs} == {LAB} and {r["scene"] for r in val.pairs} == {HOTEL}
    expect = [(p["ref_frame"], p["src_frame"]) for p in lab_pairs if p["overlap"] > 0.1]
    assert [(r["ref_frame"], r["src_frame"]) for r in train.pairs] == expect
    assert all(r["ref_frame"] < r["src_frame"] for r in train.pairs + val.pairs)
    item = train[0]
    assert item["ref_points"].dtype == np.float32 and item["src_points"].dtype == np.float32
    assert item["transform"].shape == (4, 4) and item["transform"].dtype == np.float64
    assert max(len(item["ref_points"]), len(item["src_points"])) <= 30000
    assert {"scene", "ref_frame", "src_frame", "overlap", "index"} <= set(item)
    # the augmented item still registers: GT maps src onto ref (noise 5 mm, radius 5 cm)
    raw = ThreeDMatch(
        shared_data / "3dmatch",
        split="train",
        scenes=[LAB],
        min_overlap=0.3,
        pair_cache_dir=pair_cache,
        augment=False,
        point_limit=None,
    )
    it = raw[0]
    moved = it["src_points"].astype(np.float64) @ it["transform"][:3, :3].T + it["transform"][:3, 3]
    assert np.mean(cKDTree(it["ref_points"]).query(moved)[0] < 0.05) > 0.2


def test_a_scene_in_both_splits_is_an_error(shared_data):
    cfg = _cfg(shared_data / "3dmatch", f"data.train_scenes=[{LAB}, {KITCHEN}]", f"data.val_scenes=[{KITCHEN}]")
    with pytest.raises(ValueError, match=r"in both data.train_scenes and data.val_scenes"):
        build_dataset(cfg, "train")
    with pytest.raises(ValueError, match=r"data.val_scenes=\["):
        build_dataset(_cfg(shared_data / "3dmatch", f"data.train_scenes=[{LAB}]"), "train")
    with pytest.raises(FileNotFoundError, match=r"scene 'no-such-scene' not found.*data.train_scenes"):
        build_dataset(
            _cfg(shared_data / "3dmatch", "data.train_scenes=[no-such-scene]", f"data.val_scenes=[{LAB}]"), "train"
        )


def test_split_files(shared_data, pair_cache, lab_pairs, tmp_path):
    (tmp_path / "train.txt").write_text(f"{LAB}\n\n")
    (tmp_path / "val.txt").write_text(f"# held out\n{HOTEL}\n")
    assert read_scene_list(tmp_path / "val.txt") == [HOTEL]
    cfg = _cfg(
        shared_data / "3dmatch",
        f"data.split_file={tmp_path / 'train.txt'}",
        f"data.val_split_file={tmp_path / 'val.txt'}",
        cache=pair_cache,
    )
    assert build_dataset(cfg, "train").scenes == [LAB]
    with pytest.raises(ValueError, match="set only one of them"):
        build_dataset(
            _cfg(
                shared_data / "3dmatch",
                f"data.split_file={tmp_path / 'train.txt'}",
                f"data.train_scenes=[{LAB}]",
                f"data.val_scenes=[{HOTEL}]",
            ),
            "train",
        )
    with pytest.raises(FileNotFoundError, match=r"data.split_file: expected a text file of scene names"):
        build_dataset(
            _cfg(shared_data / "3dmatch", f"data.split_file={tmp_path / 'nope.txt'}", f"data.val_scenes=[{HOTEL}]"),
            "train",
        )


def test_both_layouts_load(shared_data, pair_cache, lab_pairs, tmp_path):
    """Predator's (<root>/test/<scene>) is the shared root itself; GeoTransformer's is
    <root>/data/train/<scene> (a training scene) built from symlinks."""
    pred = ThreeDMatch(shared_data / "3dmatch", split="val", scenes=[LAB], pair_cache_dir=pair_cache, min_overlap=0.1)
    geo_root = tmp_path / "geo"
    (geo_root / "data/train").mkdir(parents=True)
    (geo_root / "data/train" / LAB).symlink_to(shared_data / "3dmatch/test" / LAB, target_is_directory=True)
    geo = ThreeDMatch(geo_root, split="val", scenes=[LAB], pair_cache_dir=pair_cache, min_overlap=0.1)
    assert geo.data_dir == geo_root / "data" and pred.data_dir == shared_data / "3dmatch"
    assert [(r["ref_frame"], r["src_frame"]) for r in geo.pairs] == [
        (r["ref_frame"], r["src_frame"]) for r in pred.pairs
    ]
    np.testing.assert_array_equal(geo[3]["ref_points"], pred[3]["ref_points"])


def test_synthetic_fraction_mixes_deterministically(shared_data, pair_cache, lab_pairs):
    from oaaformer.data.mixed import MixedPairs

    cfg = _cfg(
        shared_data / "3dmatch",
        f"data.train_scenes=[{LAB}]",
        f"data.val_scenes=[{HOTEL}]",
        "data.synthetic_fraction=0.25",
        cache=pair_cache,
    )
    a, b = build_dataset(cfg, "train"), build_dataset(cfg, "train")
    assert isinstance(a, MixedPairs)
    n_real = len(a.real)
    assert len(a) == round(n_real / 0.75) and a.num_extra == len(a) - n_real
    np.testing.assert_array_equal(a.order, b.order)
    synth = [k for k in range(len(a)) if a.order[k] >= n_real]
    assert len(synth) == a.num_extra
    item = a[synth[0]]
    assert item["source"] == "synthetic" and item["ref_points"].dtype == np.float32
    assert a[int(np.argmax(a.order < n_real))]["source"] == "real"
    other = build_dataset(
        load_config(
            "3dmatch",
            f"data.root={shared_data / '3dmatch'}",
            f"data.train_scenes=[{LAB}]",
            f"data.val_scenes=[{HOTEL}]",
            "data.synthetic_fraction=0.25",
            "data.seed=1",
            f"data.pair_cache_dir={pair_cache}",
        ),
        "train",
    )
    assert not np.array_equal(other.order, a.order)
    with pytest.raises(ValueError, match=r"data.synthetic_fraction expected in \[0, 1\)"):
        build_dataset(
            _cfg(
                shared_data / "3dmatch",
                f"data.train_scenes=[{LAB}]",
                f"data.val_scenes=[{HOTEL}]",
                "data.synthetic_fraction=1.0",
                cache=pair_cache,
            ),
            "train",
        )

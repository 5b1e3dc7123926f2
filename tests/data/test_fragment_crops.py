"""FragmentCrops: overlapping crops of one fragment as training pairs - the ground truth maps the
source onto the reference surface, the measured overlap is the GT one, the two clouds do not
share their points, items are reproducible, bad input is refused; and the real fragments load."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from oaaformer.data.fragment_crops import FragmentCrops, fragments_in
from oaaformer.data.synthetic_geometry import apply_transform, overlap_ratio
from oaaformer.data.synthetic_scenes import generate_scene_pair

from ._helpers import assert_proper_rigid


@pytest.fixture(scope="module")
def fragment() -> np.ndarray:
    """A noise-free ray-cast room fragment (its points lie on the analytic surfaces)."""
    pair = generate_scene_pair(np.random.default_rng([3, 1]), (0.3, 0.7), noise_rel=0.0)
    return np.concatenate([pair.ref_points, apply_transform(pair.src_points, pair.transform)])


def test_ground_truth_overlap_and_resampling(fragment):
    ds = FragmentCrops([fragment], num_pairs=6, seed=1, overlap_range=(0.2, 0.6))
    surface = cKDTree(fragment)
    for i in range(len(ds)):
        item = ds[i]
        T = item["transform"]
        assert_proper_rigid(T)
        src, ref = item["src_points"].astype(np.float64), item["ref_points"].astype(np.float64)
        moved = apply_transform(src, T)
        # both clouds lie on the fragment's surface (jitter 4 mm, then voxel averaging)
        for cloud in (moved, ref):
            assert np.median(surface.query(cloud)[0]) < 0.01
        # the stored overlap is the GT one, and it differs from an identity guess
        assert item["overlap"] == pytest.approx(overlap_ratio(src, ref, T, 0.0375))
        assert 0.1 <= item["overlap"] <= 0.8
        assert overlap_ratio(src, ref, np.eye(4), 0.0375) < 0.5 * item["overlap"]
        # resampled independently: (almost) no point of one cloud coincides with one of the other
        d, _ = cKDTree(ref).query(moved)
        assert np.mean(d < 1e-4) < 0.01


def test_items_are_reproducible_and_epochs_differ(fragment):
    a = FragmentCrops([fragment], num_pairs=3, seed=2)
    b = FragmentCrops([fragment], num_pairs=3, seed=2)
    for key in ("src_points", "ref_points", "transform"):
        np.testing.assert_array_equal(a[1][key], b[1][key])
    b.set_epoch(1)
    assert not np.array_equal(a[1]["transform"], b[1]["transform"])


def test_bad_input_is_refused(fragment, tmp_path):
    with pytest.raises(ValueError, match="fragments expected at least one"):
        FragmentCrops([])
    with pytest.raises(FileNotFoundError, match="does not exist"):
        FragmentCrops([tmp_path / "missing.ply"])
    with pytest.raises(ValueError, match="expected at least 2000"):
        FragmentCrops([fragment[:500]])
    with pytest.raises(ValueError, match="overlap_range"):
        FragmentCrops([fragment], overlap_range=(0.5, 0.2))
    with pytest.raises(ValueError, match="keep"):
        FragmentCrops([fragment], keep=(0.5, 1.5))
    with pytest.raises(ValueError, match="finite"):
        FragmentCrops([np.full((3000, 3), np.nan)])
    with pytest.raises(IndexError):
        FragmentCrops([fragment], num_pairs=2)[2]
    with pytest.raises(FileNotFoundError, match="no fragment files"):
        fragments_in(tmp_path)


@pytest.mark.needs_data
def test_real_fragments_give_pairs(shared_data):
    files = fragments_in(shared_data / "3dmatch" / "pairs" / "predator_demo_redkitchen_21_34")
    assert [f.name for f in files] == ["cloud_bin_21.pth", "cloud_bin_34.pth"]
    ds = FragmentCrops(files, num_pairs=2, seed=0, overlap_range=(0.1, 0.3))
    item = ds[0]
    assert item["scene"].startswith("crops-cloud_bin_")
    assert 0.05 <= item["overlap"] <= 0.4 and len(item["src_points"]) > 1000 and len(item["ref_points"]) > 1000


def test_config_mixes_crops_into_scene_training(fragment, tmp_path):
    """``data.fragment_crops``: about that fraction of the train split's items are crops; they get
    the scenes' augmentation (full rotation) and point limit, and their GT stays exact."""
    from oaaformer.config import load_config
    from oaaformer.data import build_dataset

    np.save(tmp_path / "frag.npy", fragment)
    cfg = load_config(
        "tiny-scenes",
        f"data.fragment_crops={tmp_path}",
        "data.fragment_crops_fraction=0.5",
        "train.iterations_per_epoch=16",
        "data.point_limit=1500",
    )
    ds = build_dataset(cfg, "train")
    items = [ds[i] for i in range(16)]
    from_crops = [it["scene"].startswith("crops-frag.npy") for it in items]
    assert 3 <= sum(from_crops) <= 13
    i = from_crops.index(True)
    item, raw = items[i], ds.crops[i]
    assert item["scene"] == raw["scene"] and len(item["src_points"]) <= 1500
    # the augmentation rotated one cloud: the GT changed, and still aligns the two clouds
    assert not np.allclose(item["transform"], raw["transform"])
    assert overlap_ratio(item["src_points"], item["ref_points"], item["transform"], 0.0375) > 0.5 * raw["overlap"]
    with pytest.raises(ValueError, match="synthetic-scenes training only"):
        build_dataset(load_config("tiny", f"data.fragment_crops={tmp_path}"), "train")

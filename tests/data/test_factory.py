"""build_dataset(cfg, split) picks the dataset and its options from cfg.data."""

import numpy as np
import pytest

from oaaformer.config import load_config
from oaaformer.data import ModelNet, ThreeDMatch, build_dataset

from .test_kitti import make_kitti_tree
from .test_modelnet import make_modelnet_tree
from .test_threedmatch import KITCHEN, make_geotr_tree


def test_build_3dmatch(shared_data, tmp_path):
    root = make_geotr_tree(shared_data, tmp_path / "3DMatch")
    cfg = load_config("3dmatch", f"data.root={root}", "data.benchmark=3DLoMatch", "data.rotated=true", "data.seed=3")
    ds = build_dataset(cfg, "test")
    assert isinstance(ds, ThreeDMatch) and ds.benchmark == "3DLoMatch" and ds.rotated and ds.rotation_seed == 3
    assert not ds.augment and ds.point_limit is None
    item = ds[ds.index_of(KITCHEN, 21, 34)]
    assert "ref_rotation" in item and item["info"].shape == (6, 6)


def test_build_kitti_and_modelnet(shared_data, tmp_path):
    make_kitti_tree(shared_data, tmp_path / "kitti")
    cfg = load_config("kitti", f"data.root={tmp_path / 'kitti'}")
    with pytest.raises(FileNotFoundError, match="sequences/08/velodyne"):
        build_dataset(cfg, "test")
    make_modelnet_tree(shared_data, tmp_path / "mn")
    cfg = load_config("modelnet", "data.overlap=lo")
    test = build_dataset(cfg, "test", root=str(tmp_path / "mn"))
    train = build_dataset(cfg, "train", root=str(tmp_path / "mn"))
    assert isinstance(test, ModelNet) and test.p_keep == 0.5 and test.deterministic
    assert train.p_keep == 0.7 and not train.deterministic  # one model trained on p_keep 0.7


def test_build_synthetic_and_unknown():
    ds = build_dataset(load_config("synthetic"), "val")
    item = ds[0]
    assert item["src_points"].shape[1] == 3 and np.asarray(item["transform"]).shape == (4, 4)
    cfg = load_config("synthetic")
    cfg.data.dataset = "nope"
    with pytest.raises(ValueError, match="cfg.data.dataset expected one of"):
        build_dataset(cfg, "train")

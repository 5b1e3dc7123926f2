"""``build_dataset(cfg, split, root=None)``: the dataset named by ``cfg.data.dataset``."""
from __future__ import annotations

from typing import Optional

__all__ = ["build_dataset", "DATASETS"]

DATASETS = ("3dmatch", "kitti", "modelnet", "synthetic", "synthetic-scenes")


def build_dataset(cfg, split: str, root: Optional[str] = None, world_size: int = 1):
    """Dataset for ``split`` ("train" | "val" | "test") from ``cfg.data``.

    ``root`` overrides ``cfg.data.root``. Real datasets take their options from ``cfg.data``
    (benchmark, rotated, overlap, data_dir, metadata_dir, point_limit, augment_*, seed); training
    augmentation is on for the train split only. The synthetic datasets come from
    :mod:`oaaformer.data.synthetic` (``SyntheticPairs.from_config`` when it provides one);
    ``world_size`` (DDP ranks) sizes their generated train split (one epoch = the configured
    number of optimiser steps).
    """
    d = cfg.data
    name = d.dataset
    root = root if root is not None else d.root
    if name not in DATASETS:
        raise ValueError(f"build_dataset: cfg.data.dataset expected one of {DATASETS}, got {name!r}")
    train = split == "train"
    if name == "3dmatch":
        from .threedmatch import ThreeDMatch
        return ThreeDMatch(root, split=split, benchmark=d.benchmark, rotated=d.rotated, data_dir=d.data_dir,
                           metadata_dir=d.metadata_dir, point_limit=d.point_limit if train else None,
                           augment=train, augment_noise=d.augment_noise,
                           augment_rotation=d.augment_rotation != "none", seed=d.seed, rotation_seed=d.seed)
    if name == "kitti":
        from .kitti import KittiOdometry
        return KittiOdometry(root, split=split, metadata_dir=d.metadata_dir,
                             point_limit=d.point_limit if train else None, augment=train,
                             augment_noise=d.augment_noise, augment_rotation=d.augment_rotation != "none",
                             augment_scale=d.augment_scale, augment_shift=d.augment_shift, seed=d.seed)
    if name == "modelnet":
        from .modelnet import ModelNet
        # one model is trained with p_keep 0.7 and evaluated on both settings (D19)
        return ModelNet(root, split=split, overlap="normal" if train else d.overlap, seed=d.seed)
    from . import synthetic
    cls = synthetic.SyntheticPairs
    return cls.from_config(cfg, split, world_size=world_size)

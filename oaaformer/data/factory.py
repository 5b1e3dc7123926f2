"""``build_dataset(cfg, split, root=None)``: the dataset named by ``cfg.data.dataset``."""

from __future__ import annotations

__all__ = ["build_dataset", "DATASETS", "threedmatch_scenes"]

DATASETS = ("3dmatch", "kitti", "modelnet", "synthetic", "synthetic-scenes")


def build_dataset(cfg, split: str, root: str | None = None, world_size: int = 1):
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

        scenes = threedmatch_scenes(cfg, split)
        ds = ThreeDMatch(
            root,
            split=split,
            benchmark=d.benchmark,
            rotated=d.rotated,
            data_dir=d.data_dir,
            metadata_dir=d.metadata_dir,
            point_limit=d.point_limit if train else None,
            augment=train,
            augment_noise=d.augment_noise,
            augment_rotation=d.augment_rotation != "none",
            seed=d.seed,
            rotation_seed=d.seed,
            scenes=scenes,
            min_overlap=d.min_overlap if scenes is not None else None,
            pair_cache_dir=d.pair_cache_dir,
        )
        if train and d.synthetic_fraction:
            ds = _mix_synthetic(cfg, ds)
        return ds
    if name == "kitti":
        from .kitti import KittiOdometry

        return KittiOdometry(
            root,
            split=split,
            metadata_dir=d.metadata_dir,
            point_limit=d.point_limit if train else None,
            augment=train,
            augment_noise=d.augment_noise,
            augment_rotation=d.augment_rotation != "none",
            augment_scale=d.augment_scale,
            augment_shift=d.augment_shift,
            seed=d.seed,
        )
    if name == "modelnet":
        from .modelnet import ModelNet

        # one model is trained with p_keep 0.7 and evaluated on both settings (docs/design.md, Design decisions)
        return ModelNet(root, split=split, overlap="normal" if train else d.overlap, seed=d.seed)
    if d.synthetic_fraction:
        raise ValueError(
            f"build_dataset: data.synthetic_fraction mixes synthetic-scenes pairs into 3dmatch "
            f"training only, got dataset {name!r}; set data.synthetic_fraction=0"
        )
    from . import synthetic

    cls = synthetic.SyntheticPairs
    return cls.from_config(cfg, split, world_size=world_size)


def threedmatch_scenes(cfg, split: str) -> list[str] | None:
    """The scenes of the pose-derived 3dmatch ``split`` ("train" | "val"), or None when the config
    names none (``data.train_scenes`` / ``data.split_file``, ``data.val_scenes`` /
    ``data.val_split_file``): the pkl pair lists are used then. The test split is the benchmark's."""
    from .threedmatch_pairs import read_scene_list

    d = cfg.data
    lists = {}
    for which, key, file_key in (("train", "train_scenes", "split_file"), ("val", "val_scenes", "val_split_file")):
        names, path = getattr(d, key), getattr(d, file_key)
        if names is not None and path is not None:
            raise ValueError(
                f"build_dataset: data.{key} and data.{file_key} both name the {which} scenes; set only one of them"
            )
        if path is not None:
            names = read_scene_list(path, f"data.{file_key}")
        if names is not None and not names:
            raise ValueError(f"build_dataset: data.{key} expected at least one scene name, got []")
        lists[which] = list(names) if names is not None else None
    if lists["train"] is None and lists["val"] is None:
        return None
    for which, key in (("train", "train_scenes"), ("val", "val_scenes")):
        if lists[which] is None:
            other = "val" if which == "train" else "train"
            raise ValueError(
                f"build_dataset: data.{other}_scenes is set but data.{key} is not; name the {which} "
                f"scenes too (data.{key}=[scene, ...]) so that the train and val splits are disjoint"
            )
    both = sorted(set(lists["train"]) & set(lists["val"]))
    if both:
        raise ValueError(
            f"build_dataset: scene(s) {both} are in both data.train_scenes and data.val_scenes; "
            f"a validation scene must not be trained on - remove them from one list"
        )
    return lists[split] if split in lists else None


def _mix_synthetic(cfg, real):
    """``real`` with ``cfg.data.synthetic_fraction`` of the stream replaced by synthetic-scenes pairs."""
    from .mixed import MixedPairs
    from .synthetic import OVERLAPS, SyntheticPairs

    d = cfg.data
    f = d.synthetic_fraction
    if not 0.0 <= f < 1.0:
        raise ValueError(f"build_dataset: data.synthetic_fraction expected in [0, 1), got {f!r}")
    n_extra = int(round(len(real) / (1.0 - f))) - len(real)
    if n_extra == 0:
        return real
    overlap = d.train_overlap or "all"
    if overlap not in OVERLAPS:
        raise ValueError(f"build_dataset: data.train_overlap expected one of {OVERLAPS}, got {overlap!r}")
    extra = SyntheticPairs(
        "scenes",
        overlap,
        num_pairs=n_extra,
        seed=d.seed,
        split="train",
        augment=d.augment_rotation == "full",
        augment_noise=d.augment_noise,
        point_limit=d.point_limit,
    )
    return MixedPairs(real, extra, f, seed=d.seed)

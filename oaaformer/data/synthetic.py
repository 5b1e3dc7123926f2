"""Built-in synthetic registration benchmark: needs no files and no Open3D (numpy + scipy only).

``SyntheticPairs(kind="objects")``: random asymmetric compositions of 2-5 primitives sampled on
their surface (2048 points in the unit sphere, like ModelNet40) and cropped by the ModelNet
partial-overlap protocol (``overlap="normal"``: p_keep 0.7, ``"lo"``: 0.5);
see ``synthetic_objects``.

``SyntheticPairs(kind="scenes")``: procedural rooms ray cast by a virtual depth camera and fused
into two fragments voxelised at 2.5 cm like 3DMatch, with a measured overlap in
[0.3, 0.7] (``"normal"``) or [0.1, 0.3] (``"lo"``); see ``synthetic_scenes``.

Item ``i`` depends only on ``(seed, split, kind, overlap, i)`` and the epoch (``set_epoch``; numpy
generators seeded with that tuple), never on worker, order or earlier items, so any number of
pairs can be generated on the fly in DataLoader workers. The two overlap settings of a kind share
their object / start from the same room (as ModelNet and ModelLoNet, 3DMatch and 3DLoMatch share
shapes and scenes) and differ in cropping / camera placement.

Fixed evaluation sets: ``benchmark_dataset(name)`` for the names in ``BENCHMARKS``.
"""

from __future__ import annotations

import operator

import numpy as np
from torch.utils.data import Dataset

from .synthetic_geometry import invert_transform, make_transform, rot_x, rot_y, rot_z
from .synthetic_objects import generate_object, modelnet_protocol
from .synthetic_scenes import generate_scene_pair

KINDS = ("objects", "scenes")
OVERLAPS = ("normal", "lo", "all")  # "all": both ranges (training)
SPLITS = ("train", "val", "test")
P_KEEP = {"normal": 0.7, "lo": 0.5}  # objects: ModelNet's p_keep
P_KEEP_ALL = (0.5, 0.7)  # objects "all": p_keep ~ U[0.5, 0.7]
SCENE_OVERLAP_RANGE = {"normal": (0.3, 0.7), "lo": (0.1, 0.3), "all": (0.1, 0.7)}
AUGMENT_NOISE = {"objects": 0.0, "scenes": 0.005}  # default uniform noise amplitude (3DMatch's)
VAL_PAIRS = {"objects": 200, "scenes": 100}  # from_config's validation set sizes

# The fixed evaluation sets: everyone who evaluates on these names gets the same pairs.
EVAL_SEED = 0
BENCHMARKS = {
    "synthetic": dict(kind="objects", overlap="normal", split="test", num_pairs=1000, seed=EVAL_SEED),
    "synthetic-lo": dict(kind="objects", overlap="lo", split="test", num_pairs=1000, seed=EVAL_SEED),
    "synthetic-scenes": dict(kind="scenes", overlap="normal", split="test", num_pairs=200, seed=EVAL_SEED),
    "synthetic-scenes-lo": dict(kind="scenes", overlap="lo", split="test", num_pairs=200, seed=EVAL_SEED),
}

# Stream ids mixed into the seed tuple, one per independent random stream of an item.
_STREAM_SHAPE, _STREAM_PROTOCOL, _STREAM_AUGMENT, _STREAM_LIMIT, _STREAM_SOURCE = 0, 1, 2, 3, 4


def _check_choice(name: str, value, choices) -> None:
    if value not in choices:
        raise ValueError(f"SyntheticPairs: {name} expected one of {choices}, got {value!r}")


class SyntheticPairs(Dataset):
    """Synthetic registration pairs (see the module docstring).

    Args:
        kind: ``"objects"`` (ModelNet scale, unit sphere) or ``"scenes"`` (3DMatch scale, metres).
        overlap: ``"normal"`` or ``"lo"``; for training also ``"all"``: both ranges, as 3DMatch
            training does (scenes: overlap in [0.1, 0.7]; objects: p_keep drawn per pair from
            U[0.5, 0.7], i.e. between ModelLoNet's and ModelNet's crops).
        num_pairs: dataset length (any positive number; items are generated on demand).
        seed: non-negative int; with ``split`` (and the epoch, see ``set_epoch``) it selects the pairs.
        split: ``"train"``, ``"val"`` or ``"test"`` (disjoint random streams).
        augment: training augmentation after the protocol: one of the two clouds (p = 0.5) is
            rotated by a ZYX Euler rotation with angles U[0, 2 pi), and uniform noise
            ``(U - 0.5) * augment_noise`` is added to both clouds; seeded by the index.
        augment_noise: the noise amplitude; None: 0.005 for scenes (metres), 0 for objects (the
            protocol's Gaussian jitter is their noise).
        crops, crops_fraction: scenes only - a ``FragmentCrops`` (crops of real fragments) whose
            item ``i`` replaces the generated pair ``i`` with probability ``crops_fraction``
            (seeded by the index); limit and augmentation apply to both alike.

    Item ``i`` (a dict):
        ``src_points (N, 3) float32``, ``ref_points (M, 3) float32``;
        ``transform (4, 4) float64``: src -> ref, ``ref ~= src @ R.T + t``;
        ``overlap`` (float): objects - the crop overlap ``|A ∩ B| / min(|A|, |B|)`` over the raw
        points kept by the two crops; scenes - the fraction of the smaller fragment's points with a
        neighbour in the other within 3.75 cm under ``transform``;
        ``kind``, ``setting`` (the overlap name), ``split``, ``seed``, ``index``, ``scene`` (an id
        string), ``ref_frame`` = 0, ``src_frame`` = 1;
        objects only: ``raw_points (2048, 3) float32``, the clean raw cloud in the ref frame (for
        the Chamfer distance metric). Objects have N = M = 717; scene fragments 5k-45k points
        (median ~20k).
    """

    def __init__(
        self,
        kind: str = "objects",
        overlap: str = "normal",
        num_pairs: int = 1000,
        seed: int = 0,
        split: str = "train",
        augment: bool = False,
        augment_noise: float | None = None,
        point_limit: int | None = None,
        crops=None,
        crops_fraction: float = 0.0,
    ):
        _check_choice("kind", kind, KINDS)
        _check_choice("overlap", overlap, OVERLAPS)
        _check_choice("split", split, SPLITS)
        if isinstance(num_pairs, bool) or not isinstance(num_pairs, (int, np.integer)) or num_pairs <= 0:
            raise ValueError(f"SyntheticPairs: num_pairs expected a positive int, got {num_pairs!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"SyntheticPairs: seed expected a non-negative int, got {seed!r}")
        if not isinstance(augment, (bool, np.bool_)):
            raise TypeError(f"SyntheticPairs: augment expected a bool, got {type(augment).__name__}")
        if augment_noise is None:
            augment_noise = AUGMENT_NOISE[kind]
        if not np.isfinite(augment_noise) or augment_noise < 0:
            raise ValueError(f"SyntheticPairs: augment_noise expected a finite number >= 0, got {augment_noise!r}")
        self.kind, self.overlap, self.split = kind, overlap, split
        self.num_pairs, self.seed, self.augment = int(num_pairs), int(seed), bool(augment)
        self.augment_noise = float(augment_noise)
        if point_limit is not None and (
            isinstance(point_limit, bool) or not isinstance(point_limit, (int, np.integer)) or point_limit < 3
        ):
            raise ValueError(f"SyntheticPairs: point_limit expected None or an int >= 3, got {point_limit!r}")
        self.point_limit = None if point_limit is None else int(point_limit)
        if crops is not None and kind != "scenes":
            raise ValueError(f"SyntheticPairs: crops (real fragment crops) mix into scenes only, got kind {kind!r}")
        if not 0.0 <= crops_fraction <= 1.0 or (crops is None and crops_fraction > 0):
            raise ValueError(
                f"SyntheticPairs: crops_fraction expected in [0, 1] (and crops given when > 0), got {crops_fraction!r}"
            )
        self.crops, self.crops_fraction = crops, float(crops_fraction)
        self.epoch = 0

    @classmethod
    def from_config(cls, cfg, split: str, world_size: int = 1) -> SyntheticPairs:
        """The dataset ``oaaformer.data.build_dataset`` builds for ``cfg.data.dataset`` in
        (``"synthetic"`` -> objects, ``"synthetic-scenes"`` -> scenes).

        train: ``cfg.train.iterations_per_epoch * batch_size * world_size`` pairs (iterations 1000
        if unset; ``batch_size`` is per rank, so an epoch is that many optimiser steps), seed
        ``cfg.data.seed``; the overlap setting ``cfg.data.train_overlap``, by default objects with
        p_keep 0.7 (one model serves both settings, docs/design.md, Design decisions) and scenes
        with overlap in [0.1, 0.7]; at most ``cfg.data.point_limit`` points per cloud (a random
        subset); augmentation when ``cfg.data.augment_rotation == "full"`` (the 3DMatch-based
        scene preset), noise ``cfg.data.augment_noise``. Call ``set_epoch`` each epoch for fresh
        pairs. val: ``VAL_PAIRS`` pairs of ``cfg.data.overlap``. test: the fixed evaluation set of
        that name (``benchmark_dataset``).
        """
        name = cfg.data.dataset
        if name not in ("synthetic", "synthetic-scenes"):
            raise ValueError(
                f"SyntheticPairs.from_config: cfg.data.dataset expected 'synthetic' or 'synthetic-scenes', got {name!r}"
            )
        _check_choice("split", split, SPLITS)
        kind = "objects" if name == "synthetic" else "scenes"
        if split == "test":
            return synthetic_eval_set(kind, cfg.data.overlap)
        if split == "val":
            return cls(kind, cfg.data.overlap, num_pairs=VAL_PAIRS[kind], seed=cfg.data.seed, split="val")
        if isinstance(world_size, bool) or not isinstance(world_size, (int, np.integer)) or world_size < 1:
            raise ValueError(f"SyntheticPairs.from_config: world_size expected an int >= 1, got {world_size!r}")
        per_epoch = cfg.train.iterations_per_epoch or 1000
        num_pairs = per_epoch * cfg.train.batch_size * int(world_size)
        crops = None
        if cfg.data.fragment_crops:
            if kind != "scenes":
                raise ValueError(
                    "SyntheticPairs.from_config: data.fragment_crops mixes real fragment crops into "
                    f"synthetic-scenes training only, got dataset {name!r}"
                )
            from .fragment_crops import FragmentCrops, fragments_in

            crops = FragmentCrops(
                fragments_in(cfg.data.fragment_crops),
                num_pairs=num_pairs,
                seed=cfg.data.seed,
                voxel_size=cfg.backbone.init_voxel_size,
            )
        overlap = cfg.data.train_overlap or ("normal" if kind == "objects" else "all")
        _check_choice("data.train_overlap", overlap, OVERLAPS)
        return cls(
            kind,
            overlap,
            num_pairs=num_pairs,
            seed=cfg.data.seed,
            split="train",
            augment=cfg.data.augment_rotation == "full",
            augment_noise=cfg.data.augment_noise,
            point_limit=cfg.data.point_limit,
            crops=crops,
            crops_fraction=cfg.data.fragment_crops_fraction if crops is not None else 0.0,
        )

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch's pairs: item ``i`` of epoch ``e`` depends on ``(seed, e, i, ...)``, so
        a run sees ``num_pairs`` fresh pairs per epoch (epoch 0 is the default). DataLoader
        workers pick it up when they start (i.e. without ``persistent_workers``)."""
        if isinstance(epoch, bool) or not isinstance(epoch, (int, np.integer)) or epoch < 0:
            raise ValueError(f"SyntheticPairs.set_epoch: epoch expected a non-negative int, got {epoch!r}")
        self.epoch = int(epoch)
        if self.crops is not None:
            self.crops.set_epoch(epoch)

    def __len__(self) -> int:
        return self.num_pairs

    def __repr__(self) -> str:
        return (
            f"SyntheticPairs(kind={self.kind!r}, overlap={self.overlap!r}, num_pairs={self.num_pairs}, "
            f"seed={self.seed}, split={self.split!r}, augment={self.augment})"
        )

    def _rng(self, index: int, stream: int, *extra: int) -> np.random.Generator:
        key = [self.seed, SPLITS.index(self.split), KINDS.index(self.kind), index, stream, *extra]
        if self.epoch:
            key.append(self.epoch + 1000)  # epoch 0 keeps the plain key
        return np.random.default_rng(key)

    def __getitem__(self, index) -> dict:
        try:
            i = operator.index(index)
        except TypeError:
            raise TypeError(f"SyntheticPairs: index expected an int, got {type(index).__name__}") from None
        if i < 0:
            i += self.num_pairs
        if not 0 <= i < self.num_pairs:
            raise IndexError(f"SyntheticPairs: index {index} out of range for {self.num_pairs} pairs")
        from_crops = self.crops is not None and self._rng(i, _STREAM_SOURCE).random() < self.crops_fraction
        if from_crops:
            crop = self.crops[i]
            item = {k: crop[k] for k in ("src_points", "ref_points", "transform", "overlap", "scene")}
        else:
            item = self._objects(i) if self.kind == "objects" else self._scenes(i)
        if self.point_limit is not None:
            self._limit(item, i)
        if self.augment:
            self._augment(item, i)
        item["src_points"] = np.ascontiguousarray(item["src_points"], dtype=np.float32)
        item["ref_points"] = np.ascontiguousarray(item["ref_points"], dtype=np.float32)
        if "raw_points" in item:
            item["raw_points"] = np.ascontiguousarray(item["raw_points"], dtype=np.float32)
        epoch = f"-e{self.epoch}" if self.epoch else ""
        scene = item.pop("scene") if from_crops else f"synthetic-{self.kind}-{self.split}-s{self.seed}{epoch}-{i:06d}"
        item.update(
            kind=self.kind,
            setting=self.overlap,
            split=self.split,
            seed=self.seed,
            index=i,
            scene=scene,
            ref_frame=0,
            src_frame=1,
        )
        return item

    def _objects(self, i: int) -> dict:
        raw, _ = generate_object(self._rng(i, _STREAM_SHAPE))
        if self.overlap == "all":  # its own stream: the "normal" and "lo" pairs stay as they were
            p_keep = float(self._rng(i, _STREAM_PROTOCOL, OVERLAPS.index("all")).uniform(*P_KEEP_ALL))
        else:
            p_keep = P_KEEP[self.overlap]
        pair = modelnet_protocol(raw, p_keep, self._rng(i, _STREAM_PROTOCOL))
        return {
            "src_points": pair["src_points"],
            "ref_points": pair["ref_points"],
            "transform": pair["transform"],
            "overlap": pair["overlap"],
            "raw_points": raw,
        }

    def _scenes(self, i: int) -> dict:
        rng = self._rng(i, _STREAM_PROTOCOL, OVERLAPS.index(self.overlap))
        pair = generate_scene_pair(rng, SCENE_OVERLAP_RANGE[self.overlap], room_rng=self._rng(i, _STREAM_SHAPE))
        return {
            "src_points": pair.src_points,
            "ref_points": pair.ref_points,
            "transform": pair.transform,
            "overlap": pair.overlap,
        }

    def _limit(self, item: dict, i: int) -> None:
        """A random subset of ``point_limit`` points of a larger cloud (own RNG stream,
        so pairs under the limit are unchanged)."""
        rng = self._rng(i, _STREAM_LIMIT)
        for key in ("ref_points", "src_points"):
            pts = item[key]
            if len(pts) > self.point_limit:
                item[key] = pts[np.sort(rng.permutation(len(pts))[: self.point_limit])]

    def _augment(self, item: dict, i: int) -> None:
        rng = self._rng(i, _STREAM_AUGMENT, OVERLAPS.index(self.overlap))
        a = rng.uniform(0, 2 * np.pi, 3)
        rot = make_transform(rot_z(a[0]) @ rot_y(a[1]) @ rot_x(a[2]), np.zeros(3))
        if rng.random() < 0.5:  # rotate the reference: everything in the ref frame follows
            item["ref_points"] = item["ref_points"] @ rot[:3, :3].T
            if "raw_points" in item:
                item["raw_points"] = item["raw_points"] @ rot[:3, :3].T
            item["transform"] = rot @ item["transform"]
        else:
            item["src_points"] = item["src_points"] @ rot[:3, :3].T
            item["transform"] = item["transform"] @ invert_transform(rot)
        amp = self.augment_noise
        if amp > 0:
            item["ref_points"] = item["ref_points"] + (rng.random(item["ref_points"].shape) - 0.5) * amp
            item["src_points"] = item["src_points"] + (rng.random(item["src_points"].shape) - 0.5) * amp


def synthetic_eval_set(kind: str, overlap: str = "normal") -> SyntheticPairs:
    """The fixed evaluation set of ``kind`` ("objects" | "scenes") and ``overlap`` ("normal" | "lo")."""
    _check_choice("kind", kind, KINDS)
    _check_choice("overlap", overlap, ("normal", "lo"))
    name = ("synthetic" if kind == "objects" else "synthetic-scenes") + ("-lo" if overlap == "lo" else "")
    return benchmark_dataset(name)


def benchmark_dataset(name: str) -> SyntheticPairs:
    """One of the fixed evaluation sets: ``"synthetic"``, ``"synthetic-lo"`` (objects, 1000 pairs
    each), ``"synthetic-scenes"``, ``"synthetic-scenes-lo"`` (scenes, 200 pairs each); test split,
    seed ``EVAL_SEED``, no augmentation."""
    if name not in BENCHMARKS:
        raise ValueError(f"benchmark_dataset: name expected one of {tuple(BENCHMARKS)}, got {name!r}")
    return SyntheticPairs(**BENCHMARKS[name])

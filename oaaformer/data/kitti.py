"""KITTI odometry scan pairs (the D3Feat/Predator protocol, GeoTransformer's metadata).

Layout (the official odometry one; ``<root>/dataset/...`` is accepted too)::

    <root>/sequences/XX/velodyne/NNNNNN.bin   float32 x, y, z, reflectance
    <root>/sequences/XX/calib.txt             (only with calibration="file")
    <root>/poses/XX.txt                       12 floats per line, T_w_cam0
    <root>/downsampled/XX/NNNNNN.npy          optional: pre-voxelised scans (GeoTransformer)
    <root>/metadata/{train,val,test}.pkl      optional: GeoTransformer pair lists (preferred)

Without a GeoTransformer pkl the pairs come from the D3Feat/Predator walk (:func:`kitti_pair_walk`)
and the ground truth ``M = Tr^-1 P_t1^-1 P_t0 Tr`` (scan t0 = src onto scan t1 = ref) is refined
once by Open3D point-to-point ICP on the raw scans (0.2 m, 200 iterations) and cached in a
GeoTransformer-format pkl (``<root>/icp_cache/<split>.pkl`` unless ``cache_path`` is given),
which later runs (and other tools) reuse. Open3D (the ``open3d`` extra) is imported only while
building that cache.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from . import augmentation as aug
from .formats import (
    load_fragment,
    read_geotr_kitti_pkl,
    read_kitti_calib,
    read_kitti_poses,
    read_velodyne_bin,
    write_geotr_kitti_pkl,
)
from .pair_dataset import PairDataset

__all__ = ["KittiOdometry", "kitti_pair_walk", "SPLIT_SEQUENCES", "TR_VELO_TO_CAM", "relative_velodyne_pose"]

SPLIT_SEQUENCES = {"train": (0, 1, 2, 3, 4, 5), "val": (6, 7), "test": (8, 9, 10)}
# what needs Open3D (the open3d extra), for its missing-extra message
_ICP_FEATURE = (
    "the KITTI ICP ground-truth cache (KittiOdometry without a GeoTransformer metadata pkl; "
    "refine='none' uses the raw poses)"
)
_DROPPED = {"test": {(8, 15, 58)}}  # known-bad test pair (Predator/D3Feat)

# The fixed velodyne -> camera0 calibration used by D3Feat/Predator for every sequence
TR_VELO_TO_CAM = np.array(
    [
        [7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03],
        [1.480249e-02, 7.280733e-04, -9.998902e-01, -7.631618e-02],
        [9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


def relative_velodyne_pose(pose_src: np.ndarray, pose_ref: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """``(4,4)`` mapping the velodyne scan of frame src onto that of frame ref:
    ``Tr^-1 P_ref^-1 P_src Tr`` with ``P = T_w_cam0`` (poses file) and ``Tr = T_cam0_velo``."""
    return np.linalg.inv(tr) @ np.linalg.inv(pose_ref) @ pose_src @ tr


def kitti_pair_walk(
    positions: np.ndarray, frame_ids: Iterable[int], min_distance: float = 10.0, window: int = 100
) -> list[tuple[int, int]]:
    """D3Feat/Predator pair selection on one sequence.

    From frame ``c`` (the first available frame): find the first frame in ``[c, c + window)`` whose
    camera is more than ``min_distance`` from ``c``'s; its predecessor (the last frame within
    ``min_distance``) is the partner; record ``(c, partner)`` when the partner is an available
    frame and restart from partner + 1; if none is found advance ``c`` by 1.

    Args:
        positions: ``(F, 3)`` camera positions indexed by frame number.
        frame_ids: the available frames (scans present).

    Returns:
        list of ``(src_frame, ref_frame)`` (earlier, later).
    """
    positions = np.asarray(positions, np.float64)
    ids = sorted(int(i) for i in frame_ids)
    available = set(ids)
    pairs = []
    if not ids:
        return pairs
    cur = ids[0]
    while cur in available:
        dist = np.linalg.norm(positions[cur : cur + window] - positions[cur], axis=1)
        far = np.flatnonzero(dist > min_distance)
        if len(far) == 0:
            cur += 1
            continue
        partner = cur + int(far[0]) - 1
        if partner in available:
            pairs.append((cur, partner))
            cur = partner + 1
        else:  # a missing scan (Predator would loop forever here)
            cur += 1
    return pairs


class KittiOdometry(PairDataset):
    """One KITTI odometry scan pair per item: src = earlier frame, ref = later frame.

    Args:
        root: dataset root (see module docstring).
        split: ``"train"`` (sequences 0-5) | ``"val"`` (6-7) | ``"test"`` (8-10).
        sequences: override the split's sequence ids.
        metadata_dir: folder with GeoTransformer ``<split>.pkl`` (default ``<root>/metadata``);
            used when present unless ``use_metadata=False``.
        refine: ``"icp"`` (cached ICP refinement) | ``"none"`` (raw poses) without a pkl.
        cache_path: ICP cache file (default ``<root>/icp_cache/<split>.pkl``).
        calibration: ``"fixed"`` (the D3Feat/Predator Tr) | ``"file"``
            (``sequences/XX/calib.txt``'s ``Tr``).
        voxel_size: grid used to voxelise raw scans when no ``downsampled/XX/NNNNNN.npy`` exists.
        point_limit: random subset per cloud (default 30000 for train, None else).
        augment: GeoTransformer's training augmentation (default ``split == "train"``), with
            ``augment_noise``, ``augment_rotation``, ``augment_scale``, ``augment_shift``.
        seed: base seed of the augmentation.

    Items: ``ref_points``, ``src_points (N,3) float32``, ``transform (4,4) float64`` (src -> ref),
    ``seq_id``, ``ref_frame``, ``src_frame``, ``index``.
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        sequences: Sequence[int] | None = None,
        metadata_dir: str | Path | None = None,
        use_metadata: bool = True,
        refine: str = "icp",
        cache_path: str | Path | None = None,
        calibration: str = "fixed",
        voxel_size: float = 0.3,
        point_limit: int | None = -1,
        augment: bool | None = None,
        augment_noise: float = 0.01,
        augment_rotation: bool = True,
        augment_scale: Sequence[float] | None = (0.8, 1.2),
        augment_shift: float = 2.0,
        seed: int = 0,
        icp_threshold: float = 0.2,
        icp_iterations: int = 200,
        min_distance: float = 10.0,
        verbose: bool = False,
    ):
        func = "KittiOdometry"
        if split not in SPLIT_SEQUENCES:
            raise ValueError(f"{func}: split expected one of {tuple(SPLIT_SEQUENCES)}, got {split!r}")
        if refine not in ("icp", "none"):
            raise ValueError(f"{func}: refine expected 'icp' or 'none', got {refine!r}")
        if calibration not in ("fixed", "file"):
            raise ValueError(f"{func}: calibration expected 'fixed' or 'file', got {calibration!r}")
        if root is None or not Path(root).is_dir():
            raise FileNotFoundError(
                f"{func}: expected the dataset root {root} to be a directory holding "
                f"sequences/ and poses/ (or metadata/<split>.pkl), but it does not exist"
            )
        self.root = Path(root)
        self.split = split
        self.sequences = tuple(int(s) for s in (sequences if sequences is not None else SPLIT_SEQUENCES[split]))
        self.calibration, self.voxel_size = calibration, float(voxel_size)
        self.point_limit = (30000 if split == "train" else None) if point_limit == -1 else point_limit
        self.augment = (split == "train") if augment is None else bool(augment)
        self.augment_noise, self.augment_rotation = float(augment_noise), bool(augment_rotation)
        self.augment_scale = None if augment_scale is None else tuple(float(x) for x in augment_scale)
        self.augment_shift, self.seed = float(augment_shift), int(seed)
        self.icp_threshold, self.icp_iterations = float(icp_threshold), int(icp_iterations)
        self.verbose = verbose
        base = self.root / "dataset" if (self.root / "dataset" / "sequences").is_dir() else self.root
        self.seq_dir, self.poses_dir = base / "sequences", base / "poses"
        meta = (Path(metadata_dir) if metadata_dir is not None else self.root / "metadata") / f"{split}.pkl"
        self.metadata_file = None
        if use_metadata and meta.is_file():
            records = read_geotr_kitti_pkl(meta)
            keep = set(self.sequences)
            self.pairs = [r for r in records if r["seq"] in keep]
            self.metadata_file = meta
        else:
            walked = self._walk(min_distance)
            if refine == "icp":
                cache = Path(cache_path) if cache_path is not None else self.root / "icp_cache" / f"{split}.pkl"
                self.pairs = self._refined(walked, cache)
                self.metadata_file = cache
            else:
                self.pairs = walked

    # ------------------------------------------------------------------ raw layout
    def _frames(self, seq: int) -> list[int]:
        vdir = self.seq_dir / f"{seq:02d}" / "velodyne"
        if not vdir.is_dir():
            raise FileNotFoundError(
                f"KittiOdometry: expected the scans of sequence {seq:02d} in {vdir} (NNNNNN.bin), but it does not exist"
            )
        frames = sorted(int(p.stem) for p in vdir.glob("*.bin") if re.fullmatch(r"\d+", p.stem))
        if not frames:
            raise FileNotFoundError(f"KittiOdometry: expected NNNNNN.bin scans in {vdir}, found none")
        return frames

    def _poses(self, seq: int) -> np.ndarray:
        if not hasattr(self, "_pose_cache"):
            self._pose_cache = {}
        if seq not in self._pose_cache:
            self._pose_cache[seq] = read_kitti_poses(self.poses_dir / f"{seq:02d}.txt")
        return self._pose_cache[seq]

    def _tr(self, seq: int) -> np.ndarray:
        if self.calibration == "fixed":
            return TR_VELO_TO_CAM
        path = self.seq_dir / f"{seq:02d}" / "calib.txt"
        calib = read_kitti_calib(path)
        if "Tr" not in calib:
            raise ValueError(
                f"KittiOdometry: {path}: expected a 'Tr:' line (velodyne -> camera0), got keys {sorted(calib)}"
            )
        return calib["Tr"]

    def _walk(self, min_distance: float) -> list[dict]:
        out = []
        for seq in self.sequences:
            frames = self._frames(seq)
            poses = self._poses(seq)
            if frames[-1] >= len(poses):
                raise ValueError(
                    f"KittiOdometry: {self.poses_dir / f'{seq:02d}.txt'}: expected a pose for every "
                    f"scan (frame {frames[-1]}), got {len(poses)} poses"
                )
            tr = self._tr(seq)
            for src, ref in kitti_pair_walk(poses[:, :3, 3], frames, min_distance):
                if (seq, src, ref) in _DROPPED.get(self.split, ()):
                    continue
                out.append(
                    dict(
                        seq=seq,
                        ref_frame=ref,
                        src_frame=src,
                        transform=relative_velodyne_pose(poses[src], poses[ref], tr),
                        ref_path="",
                        src_path="",
                    )
                )
        return out

    def _refined(self, walked: list[dict], cache: Path) -> list[dict]:
        """ICP-refine the walked pairs once; reuse (and extend) the cache file."""
        stored = {}
        if cache.is_file():
            stored = {(r["seq"], r["src_frame"], r["ref_frame"]): r for r in read_geotr_kitti_pkl(cache)}
        todo = [r for r in walked if (r["seq"], r["src_frame"], r["ref_frame"]) not in stored]
        if todo:
            from oaaformer.errors import require_extra

            require_extra("open3d", _ICP_FEATURE)  # before any scan is read
            try:
                cache.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise OSError(
                    f"KittiOdometry: cannot create the ICP cache folder {cache.parent} ({exc}); pass "
                    f"cache_path=<writable file>"
                ) from None
            for k, r in enumerate(todo):
                if self.verbose:
                    print(
                        f"KittiOdometry: ICP {k + 1}/{len(todo)} seq {r['seq']:02d} {r['src_frame']}->{r['ref_frame']}"
                    )
                src = read_velodyne_bin(self._bin(r["seq"], r["src_frame"]))
                ref = read_velodyne_bin(self._bin(r["seq"], r["ref_frame"]))
                stored[(r["seq"], r["src_frame"], r["ref_frame"])] = dict(
                    r, transform=icp_refine(src, ref, r["transform"], self.icp_threshold, self.icp_iterations)
                )
            write_geotr_kitti_pkl(cache, list(stored.values()))
        return [dict(r, transform=stored[(r["seq"], r["src_frame"], r["ref_frame"])]["transform"]) for r in walked]

    def _bin(self, seq: int, frame: int) -> Path:
        return self.seq_dir / f"{seq:02d}" / "velodyne" / f"{frame:06d}.bin"

    # ------------------------------------------------------------------ dataset API
    def __len__(self) -> int:
        return len(self.pairs)

    @property
    def calibration_key(self) -> str:
        return f"KittiOdometry(split={self.split},seq={self.sequences},root={self.root},v={self.voxel_size})"

    def _load(self, seq: int, frame: int, rel: str, index: int) -> np.ndarray:
        candidates = []
        if rel:
            candidates.append(self.root / rel)
        candidates.append(self.root / "downsampled" / f"{seq:02d}" / f"{frame:06d}.npy")
        for c in candidates:
            if c.is_file():
                return load_fragment(c)
        raw = self._bin(seq, frame)
        if not raw.is_file():
            raise FileNotFoundError(
                f"KittiOdometry[{index}]: expected {' or '.join(str(c) for c in candidates)} "
                f"(voxelised scan) or {raw} (raw scan) for sequence {seq:02d} frame {frame}, "
                f"but none exists"
            )
        from oaaformer.ops import grid_subsample

        pts = read_velodyne_bin(raw)
        return np.ascontiguousarray(grid_subsample(pts, np.array([len(pts)]), self.voxel_size)[0], np.float32)

    def __getitem__(self, index: int) -> dict:
        index = self._check_index(index, "KittiOdometry", "pairs")
        r = self.pairs[index]
        ref = self._load(r["seq"], r["ref_frame"], r.get("ref_path", ""), index)
        src = self._load(r["seq"], r["src_frame"], r.get("src_path", ""), index)
        T = np.array(r["transform"], np.float64)
        if self.point_limit is not None or self.augment:
            rng = aug.item_rng(self.seed, index, self.epoch)
            ref = aug.random_subset(ref, self.point_limit, rng)
            src = aug.random_subset(src, self.point_limit, rng)
            if self.augment:
                ref, src, T = aug.augment_kitti(
                    ref,
                    src,
                    T,
                    rng,
                    noise=self.augment_noise,
                    rotation=self.augment_rotation,
                    scale=self.augment_scale,
                    shift=self.augment_shift,
                )
        return dict(
            ref_points=np.ascontiguousarray(ref, np.float32),
            src_points=np.ascontiguousarray(src, np.float32),
            transform=T,
            seq_id=r["seq"],
            ref_frame=r["ref_frame"],
            src_frame=r["src_frame"],
            index=index,
        )

    def __repr__(self) -> str:
        return (
            f"KittiOdometry(split={self.split!r}, sequences={self.sequences}, pairs={len(self)}, "
            f"root={str(self.root)!r})"
        )


def icp_refine(
    src: np.ndarray, ref: np.ndarray, init: np.ndarray, threshold: float = 0.2, iterations: int = 200
) -> np.ndarray:
    """Refine ``init`` (src -> ref) by Open3D point-to-point ICP on the raw points:
    ``T_icp`` aligns ``init(src)`` to ``ref`` and the result is ``T_icp @ init`` (points are column
    vectors; Predator's ``init @ T_icp`` composes the other way round)."""
    from oaaformer.errors import require_extra

    o3d = require_extra("open3d", _ICP_FEATURE)

    def cloud(p):
        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector(np.asarray(p, np.float64))
        return pc

    src_t = aug.apply_rigid(np.asarray(src, np.float64), np.asarray(init, np.float64))
    reg = o3d.pipelines.registration.registration_icp(
        cloud(src_t),
        cloud(ref),
        threshold,
        np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations),
    )
    return np.asarray(reg.transformation, np.float64) @ np.asarray(init, np.float64)

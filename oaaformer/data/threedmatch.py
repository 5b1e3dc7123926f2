"""3DMatch / 3DLoMatch (+ rotated) fragment pairs, Predator preprocessing.

Default layout (GeoTransformer's)::

    <root>/data/{train,test}/<scene>/cloud_bin_<i>.pth
    <root>/metadata/{train,val}.pkl                      (or Predator's {train,val}_info.pkl)
    <root>/metadata/benchmarks/{3DMatch,3DLoMatch}/<scene>/{gt.log,gt.info,gt_overlap.log}

``data_dir`` / ``metadata_dir`` point elsewhere (Predator: ``data_dir=<root>/indoor``,
``metadata_dir=<OverlapPredator>/configs/indoor``, whose benchmarks sit in ``configs/benchmarks``).
Predator's layout (``<root>/{train,test}/<scene>/cloud_bin_<i>.{pth,info.txt}``, benchmarks in
``<root>/benchmarks`` or ``metadata_dir``) is detected when ``<root>/data`` does not exist.
Train/val pairs come from the pkl, or - with ``scenes`` - from the fragment poses of those scenes
(:mod:`oaaformer.data.threedmatch_pairs`: every pair ``i < j`` whose overlap passes
``min_overlap``); test pairs from the official ``gt.log`` (with ``gt.info`` information matrices
and ``gt_overlap.log`` overlaps).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from . import augmentation as aug
from .formats import load_fragment, read_3dmatch_metadata, read_gt_info, read_gt_log, read_gt_overlap
from .pair_dataset import PairDataset

__all__ = ["ThreeDMatch", "unrotate_transform"]

_BENCHMARKS = ("3DMatch", "3DLoMatch")
_SPLITS = ("train", "val", "test")


def unrotate_transform(transform: np.ndarray, ref_rotation: np.ndarray, src_rotation: np.ndarray) -> np.ndarray:
    """Map an estimate on a rotated pair back to the original frames: ``A_Q^T T A_P``,
    so the ``gt.info`` RMSE protocol applies unchanged."""
    return aug.rigid(ref_rotation).T @ np.asarray(transform, np.float64) @ aug.rigid(src_rotation)


class ThreeDMatch(PairDataset):
    """One 3DMatch fragment pair per item.

    Args:
        root: dataset root (GeoTransformer layout); may be None when both ``data_dir`` and
            ``metadata_dir`` are given.
        split: ``"train"`` | ``"val"`` | ``"test"``.
        benchmark: ``"3DMatch"`` | ``"3DLoMatch"`` (test split).
        rotated: rotate both fragments of every pair by independent Haar-uniform rotations
            seeded by ``(rotation_seed, pair index)`` (docs/design.md, Design decisions); the rotations are on the
            item (``ref_rotation``, ``src_rotation``) so that an estimate can be un-rotated.
        data_dir: folder holding ``train/`` and ``test/`` fragments (default ``<root>/data``).
        metadata_dir: folder holding the pkl files and ``benchmarks/`` (default ``<root>/metadata``).
        point_limit: random subset per cloud (None: all points); default 30000 for train, None else.
        augment: GeoTransformer's training augmentation (default: ``split == "train"``).
        augment_noise: noise amplitude; ``augment_rotation``: rotate one cloud (full range).
        min_overlap: keep only train/val pairs with overlap above this (None: all); the pkl value,
            or with ``scenes`` the pose-derived one (``threedmatch_pairs.pair_overlap``).
        seed: base seed of the training augmentation; ``rotation_seed`` that of rotated benchmarks.
        scenes: train/val - build the split from every fragment pair ``i < j`` (ref i, src j,
            GT ``inv(P_i) @ P_j`` from the ``.info.txt`` poses) of these scenes, found in
            ``<data_dir>/train/<scene>`` or ``<data_dir>/test/<scene>``, instead of the pkl.
        pair_cache_dir: where the per-scene pair overlaps are cached (default
            ``threedmatch_pairs.default_cache_dir()``).
            On the test split ``scenes`` selects benchmark scenes instead.
        benchmarks_dir: folder holding ``{3DMatch,3DLoMatch}/<scene>/gt.log`` (test split; default:
            searched under ``metadata_dir``, next to it and in ``<root>/benchmarks``).
        skip_missing: test split - keep only the listed pairs whose two fragment files exist (a root
            with some scenes or fragments); ``coverage`` then maps each scene to
            ``(pairs kept, pairs listed)``. Default: every listed pair (a missing file raises on access).

    Items: ``ref_points (M,3) float32``, ``src_points (N,3) float32``, ``transform (4,4) float64``
    (src -> ref; ``gt.log`` verbatim on the test split), ``scene``, ``ref_frame``, ``src_frame``,
    ``overlap`` (``gt_overlap.log`` on test, pkl value on train/val), ``index``; on test also
    ``info (6,6) float64``, ``num_fragments``, ``consecutive``; when rotated ``ref_rotation``,
    ``src_rotation (3,3) float64`` and ``transform_benchmark (4,4)`` (the GT before rotation).
    """

    coverage: dict | None = None  # test split / scenes: scene -> (pairs kept, pairs listed or None)

    def __init__(
        self,
        root: str | Path | None,
        split: str = "train",
        benchmark: str = "3DMatch",
        rotated: bool = False,
        data_dir: str | Path | None = None,
        metadata_dir: str | Path | None = None,
        point_limit: int | None = -1,
        augment: bool | None = None,
        augment_noise: float = 0.005,
        augment_rotation: bool = True,
        min_overlap: float | None = None,
        seed: int = 0,
        rotation_seed: int = 0,
        scenes: Sequence[str] | None = None,
        pair_cache_dir: str | Path | None = None,
        benchmarks_dir: str | Path | None = None,
        skip_missing: bool = False,
    ):
        func = "ThreeDMatch"
        if split not in _SPLITS:
            raise ValueError(f"{func}: split expected one of {_SPLITS}, got {split!r}")
        if benchmark not in _BENCHMARKS:
            raise ValueError(f"{func}: benchmark expected one of {_BENCHMARKS}, got {benchmark!r}")
        if scenes is not None and (
            isinstance(scenes, str) or not all(isinstance(x, str) for x in scenes) or not scenes
        ):
            raise ValueError(f"{func}: scenes expected a non-empty list of scene names, got {scenes!r}")
        need_metadata = scenes is None or split == "test"
        if root is None and (data_dir is None or (need_metadata and metadata_dir is None and benchmarks_dir is None)):
            raise ValueError(f"{func}: root expected a directory (or both data_dir and metadata_dir), got None")
        if root is not None and not Path(root).is_dir():
            raise FileNotFoundError(
                f"{func}: expected the dataset root {root} to be a directory holding "
                f"data/ and metadata/ (GeoTransformer) or test/ (Predator), but it does not exist"
            )
        self.root = Path(root) if root is not None else None
        self.data_dir = Path(data_dir) if data_dir is not None else self._default_data_dir()
        if metadata_dir is not None:
            self.metadata_dir = Path(metadata_dir)
        elif self.root is None:
            self.metadata_dir = None
        elif self.data_dir == self.root and not (self.root / "metadata").is_dir():
            self.metadata_dir = self.root  # Predator layout without metadata/: benchmarks/ sits in the root
        else:
            self.metadata_dir = self.root / "metadata"
        self.benchmarks_dir = Path(benchmarks_dir) if benchmarks_dir is not None else None
        checks = [("data_dir", self.data_dir)]
        if need_metadata and not (split == "test" and self.benchmarks_dir is not None):
            checks.append(("metadata_dir", self.metadata_dir))
        if self.benchmarks_dir is not None:
            checks.append(("benchmarks_dir", self.benchmarks_dir))
        for name, d in checks:
            if not d.is_dir():
                raise FileNotFoundError(f"{func}: expected {name} {d} to be a directory, but it does not exist")
        self.split, self.benchmark, self.rotated = split, benchmark, bool(rotated)
        self.scenes = list(scenes) if scenes is not None else None
        self.pair_cache_dir = pair_cache_dir
        self.skip_missing = bool(skip_missing)
        self.point_limit = (30000 if split == "train" else None) if point_limit == -1 else point_limit
        self.augment = (split == "train") if augment is None else bool(augment)
        self.augment_noise, self.augment_rotation = float(augment_noise), bool(augment_rotation)
        self.seed, self.rotation_seed = int(seed), int(rotation_seed)
        if split == "test":
            self.pairs = self._read_benchmark()
        elif self.scenes is not None:
            self.pairs = self._read_pose_pairs(min_overlap)
            self.coverage = {sc: (sum(r["scene"] == sc for r in self.pairs), None) for sc in self.scenes}
        else:
            self.pairs = self._read_pkl(min_overlap)

    def _default_data_dir(self) -> Path:
        """``<root>/data`` (GeoTransformer) if it exists, else ``<root>`` when it holds ``test/`` or
        ``train/`` (Predator), else ``<root>/data`` (reported missing)."""
        if (self.root / "data").is_dir():
            return self.root / "data"
        if (self.root / "test").is_dir() or (self.root / "train").is_dir():
            return self.root
        return self.root / "data"

    # ------------------------------------------------------------------ metadata
    def _read_pose_pairs(self, min_overlap) -> list[dict]:
        from .threedmatch_pairs import find_scene_dir, scene_pairs

        records = []
        self.scene_dirs = {}
        for scene in self.scenes:
            scene_dir = find_scene_dir(self.data_dir, scene)
            pairs = scene_pairs(scene_dir, cache_dir=self.pair_cache_dir)
            if not pairs:
                raise FileNotFoundError(
                    f"ThreeDMatch: expected fragments cloud_bin_N.pth with cloud_bin_N.info.txt "
                    f"in {scene_dir} (scene {scene!r}), found fewer than two"
                )
            self.scene_dirs[scene] = scene_dir
            for r in pairs:
                if min_overlap is None or r["overlap"] > min_overlap:
                    records.append(dict(r, scene=scene))
        self.metadata_file = None
        return records

    def _read_pkl(self, min_overlap) -> list[dict]:
        candidates = [self.metadata_dir / f"{self.split}.pkl", self.metadata_dir / f"{self.split}_info.pkl"]
        path = next((p for p in candidates if p.is_file()), None)
        if path is None:
            raise FileNotFoundError(
                f"ThreeDMatch: expected the {self.split} pair list at "
                f"{candidates[0]} (GeoTransformer) or {candidates[1]} (Predator), "
                f"but neither exists"
            )
        records = read_3dmatch_metadata(path)
        if min_overlap is not None:
            records = [r for r in records if r["overlap"] > min_overlap]
        for r in records:
            r["ref_path"] = self.data_dir / r["ref_path"]
            r["src_path"] = self.data_dir / r["src_path"]
        self.metadata_file = path
        return records

    def _benchmark_dir(self) -> Path:
        if self.benchmarks_dir is not None:
            candidates = [self.benchmarks_dir / self.benchmark, self.benchmarks_dir]
            for c in candidates:
                if c.is_dir() and any((d / "gt.log").is_file() for d in c.iterdir() if d.is_dir()):
                    return c
            raise FileNotFoundError(
                f"ThreeDMatch: expected the {self.benchmark} benchmark folder "
                f"(<scene>/gt.log, gt.info, gt_overlap.log) at {candidates[0]}, but it does "
                f"not exist; point benchmarks_dir at the folder holding 3DMatch/ and 3DLoMatch/"
            )
        candidates = [
            self.metadata_dir / "benchmarks" / self.benchmark,
            self.metadata_dir / self.benchmark,
            self.metadata_dir.parent / "benchmarks" / self.benchmark,
        ]
        if self.root is not None:
            candidates.append(self.root / "benchmarks" / self.benchmark)
        for c in candidates:
            if c.is_dir():
                return c
        raise FileNotFoundError(
            f"ThreeDMatch: expected the {self.benchmark} benchmark folder "
            f"(<scene>/gt.log, gt.info, gt_overlap.log) at {candidates[0]}, but it does not "
            f"exist (also tried {', '.join(str(c) for c in candidates[1:])})"
        )

    def _benchmark_file(self, bdir: Path, scene: str, name: str) -> Path:
        """``<bdir>/<scene>/<name>``, or GeoTransformer's copy of it when one sits beside the
        benchmarks folder (``<bdir>/../../benchmarks_geotransformer_variant/<benchmark>/<scene>/<name>``:
        it fixes the Predator/RegTR copy's all-zero gt.info entry)."""
        variant = bdir.parent.parent / "benchmarks_geotransformer_variant" / bdir.name / scene / name
        return variant if variant.is_file() else bdir / scene / name

    def _read_benchmark(self) -> list[dict]:
        bdir = self._benchmark_dir()
        self.metadata_file = bdir
        scenes = sorted(p.name for p in bdir.iterdir() if p.is_dir() and (p / "gt.log").is_file())
        if not scenes:
            raise FileNotFoundError(f"ThreeDMatch: expected scene folders <scene>/gt.log in {bdir}, found none")
        if self.scenes is not None:
            unknown = [x for x in self.scenes if x not in scenes]
            if unknown:
                raise ValueError(
                    f"ThreeDMatch: scenes {unknown} are not scenes of {self.benchmark} (in {bdir}); "
                    f"expected some of {scenes}"
                )
            scenes = [x for x in scenes if x in self.scenes]
        records = []
        self.coverage = {}  # scene -> (pairs kept, pairs listed in gt.log)
        self.benchmark_files = {}
        for scene in scenes:
            files = {n: self._benchmark_file(bdir, scene, n) for n in ("gt.log", "gt.info", "gt_overlap.log")}
            self.benchmark_files[scene] = files
            log = read_gt_log(files["gt.log"])
            info = read_gt_info(files["gt.info"])
            ov_pairs, ov = read_gt_overlap(files["gt_overlap.log"])
            info_at = info.lookup()
            ov_at = {(int(a), int(b)): float(v) for (a, b), v in zip(ov_pairs, ov)}
            zero = []
            scene_dir = self.data_dir / "test" / scene
            kept = 0
            for k, (i, j) in enumerate(log.pairs):
                i, j = int(i), int(j)
                if (i, j) not in info_at:
                    raise ValueError(
                        f"ThreeDMatch: {files['gt.info']}: expected an entry for pair "
                        f"{i} {j} listed in {files['gt.log']}, found none"
                    )
                ref_path = scene_dir / f"cloud_bin_{i}.pth"
                src_path = scene_dir / f"cloud_bin_{j}.pth"
                if self.skip_missing and not (ref_path.is_file() and src_path.is_file()):
                    continue
                kept += 1
                m = info.matrices[info_at[(i, j)]]
                if m[0, 0] <= 0:
                    zero.append((i, j))
                records.append(
                    dict(
                        scene=scene,
                        ref_frame=i,
                        src_frame=j,
                        transform=log.matrices[k],
                        overlap=ov_at.get((i, j), float("nan")),
                        info=m,
                        num_fragments=int(log.num_fragments[k]),
                        ref_path=ref_path,
                        src_path=src_path,
                    )
                )
            self.coverage[scene] = (kept, len(log.pairs))
            if zero:
                warnings.warn(
                    f"ThreeDMatch: {files['gt.info']} has information matrices with "
                    f"Sigma_00 = 0 for pairs {zero} (the Predator/RegTR copy's known defect); use "
                    f"GeoTransformer's copy of the benchmark files, or score these pairs as failures",
                    stacklevel=3,
                )
        return records

    # ------------------------------------------------------------------ dataset API
    def __len__(self) -> int:
        return len(self.pairs)

    @property
    def calibration_key(self) -> str:
        scenes = f",scenes={','.join(self.scenes)}" if self.scenes is not None else ""
        return f"ThreeDMatch(split={self.split},benchmark={self.benchmark},root={self.data_dir}{scenes})"

    def index_of(self, scene: str, ref_frame: int, src_frame: int) -> int:
        """Item index of the pair (scene, ref_frame, src_frame); ``KeyError`` when absent."""
        for k, r in enumerate(self.pairs):
            if r["scene"] == scene and r["ref_frame"] == ref_frame and r["src_frame"] == src_frame:
                return k
        raise KeyError(
            f"ThreeDMatch: no pair ({scene!r}, ref {ref_frame}, src {src_frame}) in the "
            f"{self.split} split ({self.benchmark})"
        )

    def pair_rotations(self, index: int) -> tuple:
        """The rotated benchmark's ``(A_ref, A_src)`` of pair ``index``: two Haar-uniform ``(3,3)``
        rotations drawn from ``default_rng([rotation_seed, index])`` (ref first)."""
        rng = np.random.default_rng([self.rotation_seed, int(index)])
        return aug.haar_rotation(rng), aug.haar_rotation(rng)

    def _load(self, path: Path, index: int, role: str) -> np.ndarray:
        r = self.pairs[index]
        if not path.is_file():
            raise FileNotFoundError(
                f"ThreeDMatch[{index}]: expected {path} ({role} fragment of "
                f"{r['scene']} pair {r['ref_frame']}-{r['src_frame']}), but it does not exist"
            )
        return load_fragment(path)

    def __getitem__(self, index: int) -> dict:
        index = self._check_index(index, "ThreeDMatch", "pairs")
        r = self.pairs[index]
        ref = self._load(Path(r["ref_path"]), index, "reference")
        src = self._load(Path(r["src_path"]), index, "source")
        T = np.array(r["transform"], np.float64)
        item = dict(
            scene=r["scene"], ref_frame=r["ref_frame"], src_frame=r["src_frame"], overlap=r["overlap"], index=index
        )
        if self.split == "test":
            item.update(
                info=np.array(r["info"], np.float64),
                num_fragments=r["num_fragments"],
                consecutive=r["src_frame"] == r["ref_frame"] + 1,
            )
        if self.point_limit is not None or self.augment:
            rng = aug.item_rng(self.seed, index, self.epoch)
            ref = aug.random_subset(ref, self.point_limit, rng)
            src = aug.random_subset(src, self.point_limit, rng)
            if self.augment:
                ref, src, T = aug.augment_3dmatch(
                    ref, src, T, rng, noise=self.augment_noise, rotation=self.augment_rotation
                )
        if self.rotated:
            A_ref, A_src = self.pair_rotations(index)
            ref = aug.apply_rigid(ref, aug.rigid(A_ref))
            src = aug.apply_rigid(src, aug.rigid(A_src))
            item.update(ref_rotation=A_ref, src_rotation=A_src, transform_benchmark=T)
            T = aug.transform_rotated_pair(T, A_ref, A_src)
        item.update(
            ref_points=np.ascontiguousarray(ref, np.float32),
            src_points=np.ascontiguousarray(src, np.float32),
            transform=T,
        )
        return item

    def __repr__(self) -> str:
        return (
            f"ThreeDMatch(split={self.split!r}, benchmark={self.benchmark!r}, rotated={self.rotated}, "
            f"pairs={len(self)}, data_dir={str(self.data_dir)!r})"
        )

"""Training pairs cut from real scans: two overlapping ball crops of one fragment, each resampled
on its own and moved by its own rigid motion.

Item ``i`` (seeded by ``(seed, epoch, i)``, like ``SyntheticPairs``):
1. a fragment ``k`` of the given list (voxelised at ``voxel_size`` once, at construction);
2. crops A and B: the points within ``r`` of two random fragment points 0.4-2 m apart, where
   ``r`` (within ``crop_radius``) is bisected until the crops' shared fraction
   ``|A ∩ B| / min(|A|, |B|)`` hits a random target in ``overlap_range`` (redrawn up to 20 times);
3. resampling, so that the two clouds do not share their points exactly (which would make
   matching trivial): each crop keeps a random ``keep`` fraction of its points, is jittered by
   Gaussian noise of ``jitter`` (m) and re-voxelised on a grid with a random offset;
4. motion: the source is rotated by up to ``rot_mag_deg`` about a random axis and shifted by up
   to ``trans_mag`` per axis; ``transform`` undoes it (src -> ref).

The item's ``overlap`` is measured on the final clouds like the scenes' (fraction of the smaller
cloud's points with a neighbour in the other within 1.5 voxels under ``transform``), so it can
fall slightly outside ``overlap_range``. Crops are training data only: the fragments they come
from must not be evaluated on (see ``docs/model_card.md``).
"""

from __future__ import annotations

import operator
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .pair_dataset import PairDataset
from .synthetic_geometry import (
    apply_transform,
    axis_angle_to_matrix,
    invert_transform,
    make_transform,
    overlap_ratio,
    voxel_barycentres,
)

MIN_CROP_POINTS = 2000
FRAGMENT_EXTENSIONS = (".pth", ".pt", ".ply", ".pcd", ".npy", ".npz")  # point files; not .txt (3DMatch .info.txt)


def _crop_overlap(dist_a: np.ndarray, dist_b: np.ndarray, radius: float) -> float:
    """Shared fraction ``|A ∩ B| / min(|A|, |B|)`` of the balls of ``radius`` whose point
    distances to the centres are ``dist_a``, ``dist_b`` ``(N,)``."""
    in_a, in_b = dist_a < radius, dist_b < radius
    small = min(in_a.sum(), in_b.sum())
    return float((in_a & in_b).sum() / small) if small else 0.0


class FragmentCrops(PairDataset):
    """Overlapping crops of real fragments as registration pairs (see the module docstring).

    Args:
        fragments: fragment files (any format ``oaaformer.io.read_points`` reads, metres) or
            ``(N, 3)`` arrays; at least one, each with at least ``MIN_CROP_POINTS`` points after
            voxelisation.
        num_pairs: dataset length; seed: non-negative int; ``set_epoch`` draws fresh pairs.
        overlap_range: ``(lo, hi)`` target range of the crops' shared fraction, ``0 < lo < hi <= 1``.
        crop_radius: ``(min, max)`` range of the balls' radius (m); voxel_size: grid of the
            fragments and crops (m).
        keep: ``(min, max)`` fraction of each crop's points kept before re-voxelisation.
        jitter: Gaussian noise std (m) added before re-voxelisation.
        rot_mag_deg, trans_mag: the source's random motion.

    Item: ``src_points (N, 3) float32``, ``ref_points (M, 3) float32``, ``transform (4, 4)
    float64`` (``ref ~= src @ R.T + t``), ``overlap`` (float), ``scene`` (an id), ``index``.
    """

    def __init__(
        self,
        fragments: Sequence,
        num_pairs: int = 1000,
        seed: int = 0,
        overlap_range: tuple = (0.1, 0.7),
        crop_radius: tuple = (0.6, 2.5),
        voxel_size: float = 0.025,
        keep: tuple = (0.7, 0.95),
        jitter: float = 0.004,
        rot_mag_deg: float = 45.0,
        trans_mag: float = 0.5,
    ):
        if isinstance(num_pairs, bool) or not isinstance(num_pairs, (int, np.integer)) or num_pairs <= 0:
            raise ValueError(f"FragmentCrops: num_pairs expected a positive int, got {num_pairs!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"FragmentCrops: seed expected a non-negative int, got {seed!r}")
        lo, hi = overlap_range
        if not 0.0 < lo < hi <= 1.0:
            raise ValueError(f"FragmentCrops: overlap_range expected 0 < lo < hi <= 1, got {overlap_range!r}")
        for name, (a, b) in (("crop_radius", crop_radius), ("keep", keep)):
            if not 0.0 < a <= b or (name == "keep" and b > 1.0):
                raise ValueError(
                    f"FragmentCrops: {name} expected 0 < min <= max{' <= 1' if name == 'keep' else ''}, got {(a, b)!r}"
                )
        if not voxel_size > 0 or not jitter >= 0:
            raise ValueError(f"FragmentCrops: voxel_size expected > 0 and jitter >= 0, got {voxel_size!r}, {jitter!r}")
        if len(fragments) == 0:
            raise ValueError("FragmentCrops: fragments expected at least one fragment file or array, got none")
        self.names, self.fragments = [], []
        for k, f in enumerate(fragments):
            pts = self._read(f, k)
            grid = voxel_barycentres(pts, voxel_size)
            if len(grid) < MIN_CROP_POINTS:
                raise ValueError(
                    f"FragmentCrops: fragment {self._name(f, k)} has {len(grid)} points at "
                    f"{voxel_size} m voxels, expected at least {MIN_CROP_POINTS}"
                )
            self.names.append(self._name(f, k))
            self.fragments.append(grid)
        self.num_pairs, self.seed, self.epoch = int(num_pairs), int(seed), 0
        self.overlap_range, self.crop_radius, self.keep = (float(lo), float(hi)), crop_radius, keep
        self.voxel_size, self.jitter = float(voxel_size), float(jitter)
        self.rot_mag_deg, self.trans_mag = float(rot_mag_deg), float(trans_mag)

    @staticmethod
    def _name(f, k: int) -> str:
        return Path(f).name if isinstance(f, (str, Path)) else f"array{k}"

    @staticmethod
    def _read(f, k: int) -> np.ndarray:
        if isinstance(f, (str, Path)):  # read_points validates (and names a missing file)
            from oaaformer.io import read_points

            return read_points(f)
        pts = np.asarray(f, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
            raise ValueError(f"FragmentCrops: fragment {k} expected finite (N, 3) points, got shape {pts.shape}")
        return pts

    def set_epoch(self, epoch: int) -> None:
        if isinstance(epoch, bool) or not isinstance(epoch, (int, np.integer)) or epoch < 0:
            raise ValueError(f"FragmentCrops.set_epoch: epoch expected a non-negative int, got {epoch!r}")
        super().set_epoch(epoch)

    def __len__(self) -> int:
        return self.num_pairs

    def __getitem__(self, index) -> dict:
        try:
            i = self._check_index(operator.index(index), "FragmentCrops", "pairs")
        except TypeError:
            raise TypeError(f"FragmentCrops: index expected an int, got {type(index).__name__}") from None
        rng = np.random.default_rng([self.seed, self.epoch, i, 7])
        k = int(rng.integers(len(self.fragments)))
        pts = self.fragments[k]
        ref_idx, src_idx = self._crops(pts, rng)
        ref = self._resample(pts[ref_idx], rng)
        src_local = self._resample(pts[src_idx], rng)
        motion = make_transform(
            axis_angle_to_matrix(rng.normal(size=3), np.deg2rad(rng.uniform(0, self.rot_mag_deg))),
            rng.uniform(-self.trans_mag, self.trans_mag, 3),
        )
        src = apply_transform(src_local, motion)
        transform = invert_transform(motion)
        ov = overlap_ratio(src, ref, transform, 1.5 * self.voxel_size)
        return {
            "src_points": np.ascontiguousarray(src[rng.permutation(len(src))], np.float32),
            "ref_points": np.ascontiguousarray(ref[rng.permutation(len(ref))], np.float32),
            "transform": transform,
            "overlap": ov,
            "index": i,
            "scene": f"crops-{self.names[k]}-s{self.seed}-e{self.epoch}-{i:06d}",
            "ref_frame": 0,
            "src_frame": 1,
        }

    def _crops(self, pts: np.ndarray, rng: np.random.Generator) -> tuple:
        """Indices of crops A and B: balls of one radius ``r`` around two random fragment points
        (so both crops lie mostly inside the fragment) 0.4-2 m apart, ``r`` bisected within
        ``crop_radius`` until the shared fraction hits a random target in the range (the shared
        fraction grows with ``r``). The last draw's crops if none is found in 20 draws."""
        lo, hi = self.overlap_range
        r_min, r_max = self.crop_radius
        for _ in range(20):
            a = pts[rng.integers(len(pts))]
            dist_a = np.linalg.norm(pts - a, axis=1)
            far = np.flatnonzero((dist_a > 0.4) & (dist_a < 2.0))
            if len(far) == 0:
                continue
            dist_b = np.linalg.norm(pts - pts[far[rng.integers(len(far))]], axis=1)
            target = rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo))
            r_lo, r_hi = r_min, r_max
            for _ in range(14):
                r = 0.5 * (r_lo + r_hi)
                ov = _crop_overlap(dist_a, dist_b, r)
                if ov < target:
                    r_lo = r
                else:
                    r_hi = r
            in_a, in_b = np.flatnonzero(dist_a < r), np.flatnonzero(dist_b < r)
            if lo <= ov <= hi and min(len(in_a), len(in_b)) >= MIN_CROP_POINTS // 2:
                return in_a, in_b
        return in_a, in_b

    def _resample(self, pts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        keep = pts[rng.random(len(pts)) < rng.uniform(*self.keep)]
        noisy = keep + rng.normal(0.0, self.jitter, keep.shape)
        offset = rng.uniform(0, self.voxel_size, 3)
        return voxel_barycentres(noisy + offset, self.voxel_size) - offset


def fragments_in(folder) -> list:
    """The fragment files (``FRAGMENT_EXTENSIONS``) directly under ``folder``, sorted, or else those
    of its sub-folders (a ``3dmatch/pairs``-style tree)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"fragments_in: folder {folder} does not exist")
    exts = set(FRAGMENT_EXTENSIONS)
    files = sorted(p for p in folder.iterdir() if p.suffix in exts)
    if not files:
        files = sorted(p for d in sorted(folder.iterdir()) if d.is_dir() for p in d.iterdir() if p.suffix in exts)
    if not files:
        raise FileNotFoundError(f"fragments_in: no fragment files ({', '.join(FRAGMENT_EXTENSIONS)}) in {folder}")
    return files

"""ModelNet40 / ModelLoNet partial-overlap pairs (RPM-Net protocol as used by Predator/RegTR).

Layout: ``<root>/{shape_names.txt, train_files.txt, test_files.txt, ply_data_*.h5}`` (the
``modelnet40_ply_hdf5_2048`` folder); each h5 holds ``data (B,2048,3)`` and ``label (B,1)``.
Category halves: the first 20 names of ``shape_names.txt`` in alphabetical order (half1,
airplane ... lamp) and the other 20 (half2). Splits: train = train files x half1, val = test files
x half1, test = test files x half2.

Per sample (raw model X): src = ref = X; crop src then ref by random half-spaces keeping
``p_keep`` (0.7 ModelNet, 0.5 ModelLoNet); transform src by ``[R | t]`` (Euler angles in
[0, 45 deg], ``t`` in [-0.5, 0.5]^3), GT = inverse; resample each cloud to 717 points; Gaussian
jitter (sigma 0.01, clip 0.05) src then ref; shuffle ref then src. At val/test time the legacy
numpy RNG is reseeded with the sample index before the crop, the transform and the resampling
(the jitter and shuffle continue the stream), which reproduces the reference benchmark.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from . import augmentation as aug
from .pair_dataset import PairDataset

__all__ = ["ModelNet", "modelnet_sample", "P_KEEP"]

P_KEEP = {"normal": 0.7, "lo": 0.5}


def modelnet_sample(
    raw: np.ndarray,
    p_keep: float,
    index: int | None = None,
    rs=None,
    num_points: int = 717,
    rot_mag: float = 45.0,
    trans_mag: float = 0.5,
    noise: bool = True,
) -> dict:
    """One pair from one raw model ``raw (n,3) float32`` by the protocol above.

    ``index`` given: deterministic (legacy ``RandomState(index)`` at the three reseed points,
    equal to ``np.random.seed(index)`` in the reference). Otherwise ``rs`` (a RandomState) drives
    every draw. Returns ``src_points``, ``ref_points (num_points,3) float32``, ``transform (4,4)
    float64`` (src -> ref, computed in float32 as the reference), ``overlap`` (fraction of the
    cropped source whose raw points survive the reference crop), ``raw_points`` (X).
    """
    if (index is None) == (rs is None):
        raise ValueError("modelnet_sample: expected exactly one of index (deterministic) or rs (random stream)")
    raw = np.asarray(raw, np.float32)

    def stream():
        return np.random.RandomState(int(index)) if index is not None else rs

    r = stream()
    src_mask = aug.modelnet_crop(raw, p_keep, r)
    ref_mask = aug.modelnet_crop(raw, p_keep, r)
    src, ref = raw[src_mask], raw[ref_mask]
    overlap = float(np.sum(src_mask & ref_mask) / max(1, np.sum(src_mask)))

    r = stream()
    g = aug.modelnet_euler_transform(r, rot_mag, trans_mag)  # (3,4) float32 [R | t], src perturbation
    rot, trans = g[:, :3], g[:, 3:4]
    src = (np.einsum("ij,bj->bi", rot, src) + trans.T).astype(np.float32)
    irot = rot.T
    gt = np.concatenate([irot, -irot @ trans], axis=1)  # (3,4) float32, src -> ref

    r = stream()
    src = src[aug.modelnet_resample(src, num_points, r)]
    ref = ref[aug.modelnet_resample(ref, num_points, r)]
    if noise:
        src = aug.modelnet_jitter(src, r)
        ref = aug.modelnet_jitter(ref, r)
    ref = ref[r.permutation(len(ref))]
    src = src[r.permutation(len(src))]
    T = np.eye(4)
    T[:3, :] = gt.astype(np.float64)
    return dict(
        src_points=np.ascontiguousarray(src, np.float32),
        ref_points=np.ascontiguousarray(ref, np.float32),
        transform=T,
        overlap=overlap,
        raw_points=raw,
    )


def _read_list(func: str, path: Path, what: str) -> list[str]:
    if not path.is_file():
        raise FileNotFoundError(f"{func}: expected {what} at {path}, but it does not exist")
    return [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]


def _read_h5(func: str, path: Path, keep_labels: np.ndarray):
    import h5py  # lazily: only ModelNet needs it

    if not path.is_file():
        raise FileNotFoundError(
            f"{func}: expected the h5 file {path} (listed in the split's *_files.txt), but it does not exist"
        )
    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in ("data", "label") if k not in f]
            if missing:
                raise ValueError(
                    f"{func}: {path}: expected h5 datasets 'data' (B,N,3) and 'label' (B,1), "
                    f"missing {missing} (found {sorted(f.keys())})"
                )
            data = np.asarray(f["data"][:], np.float32)
            labels = np.asarray(f["label"][:]).reshape(-1).astype(np.int64)
    except ValueError:
        raise
    except OSError as exc:
        raise ValueError(f"{func}: {path} is not a readable HDF5 file ({exc})") from None
    if data.ndim != 3 or data.shape[2] < 3 or len(labels) != len(data):
        raise ValueError(
            f"{func}: {path}: expected 'data' (B,N,3) and 'label' (B,1) with the same B, got "
            f"{data.shape} and {len(labels)} labels"
        )
    mask = np.isin(labels, keep_labels)
    return data[mask, :, :3], labels[mask]


class ModelNet(PairDataset):
    """ModelNet40 (``overlap="normal"``, p_keep 0.7) / ModelLoNet (``"lo"``, 0.5) pairs.

    Args:
        root: the ``modelnet40_ply_hdf5_2048`` folder.
        split: ``"train"`` | ``"val"`` | ``"test"``.
        overlap: ``"normal"`` | ``"lo"``; ``p_keep`` overrides it.
        categories: category names to keep (default: the split's half).
        deterministic: reseed per sample index (default: val/test yes, train no).
        num_points, rot_mag, trans_mag: protocol constants (717, 45 deg, 0.5).
        seed: base seed of the training stream.

    Items: ``ref_points``, ``src_points (717,3) float32``, ``transform (4,4) float64`` (src -> ref),
    ``raw_points (2048,3) float32`` (clean model in the ref frame, for the Chamfer distance),
    ``label``, ``category``, ``overlap``, ``index``.
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        overlap: str = "normal",
        categories: Sequence[str] | None = None,
        deterministic: bool | None = None,
        p_keep: float | None = None,
        num_points: int = 717,
        rot_mag: float = 45.0,
        trans_mag: float = 0.5,
        noise: bool = True,
        seed: int = 0,
    ):
        func = "ModelNet"
        if split not in ("train", "val", "test"):
            raise ValueError(f"{func}: split expected 'train', 'val' or 'test', got {split!r}")
        if overlap not in P_KEEP:
            raise ValueError(f"{func}: overlap expected one of {tuple(P_KEEP)}, got {overlap!r}")
        if root is None or not Path(root).is_dir():
            raise FileNotFoundError(
                f"{func}: expected the modelnet40_ply_hdf5_2048 folder {root} (shape_names.txt, "
                f"train_files.txt, test_files.txt, ply_data_*.h5), but it does not exist"
            )
        self.root = Path(root)
        self.split, self.overlap = split, overlap
        self.p_keep = float(P_KEEP[overlap] if p_keep is None else p_keep)
        self.deterministic = (split != "train") if deterministic is None else bool(deterministic)
        self.num_points, self.rot_mag, self.trans_mag, self.noise = int(num_points), rot_mag, trans_mag, noise
        self.seed = int(seed)
        self.classes = _read_list(func, self.root / "shape_names.txt", "the category list shape_names.txt")
        if categories is None:
            names = sorted(self.classes)
            categories = names[: len(names) // 2] if split in ("train", "val") else names[len(names) // 2 :]
        unknown = [c for c in categories if c not in self.classes]
        if unknown:
            raise ValueError(
                f"{func}: categories expected names from {self.root / 'shape_names.txt'}, got unknown {unknown}"
            )
        self.categories = list(categories)
        keep = np.array([self.classes.index(c) for c in self.categories], np.int64)
        subset = "train" if split == "train" else "test"
        files = _read_list(func, self.root / f"{subset}_files.txt", f"the h5 file list {subset}_files.txt")
        data, labels = [], []
        for entry in files:
            d, l = _read_h5(func, self.root / Path(entry).name, keep)
            data.append(d)
            labels.append(l)
        self.data = np.concatenate(data) if data else np.zeros((0, 2048, 3), np.float32)
        self.labels = np.concatenate(labels) if labels else np.zeros((0,), np.int64)
        self._rs = None

    def __len__(self) -> int:
        return len(self.data)

    @property
    def calibration_key(self) -> str:
        return f"ModelNet(split={self.split},p_keep={self.p_keep},root={self.root})"

    def __getitem__(self, index: int) -> dict:
        index = self._check_index(index, "ModelNet", "models")
        kwargs = dict(num_points=self.num_points, rot_mag=self.rot_mag, trans_mag=self.trans_mag, noise=self.noise)
        if self.deterministic:
            item = modelnet_sample(self.data[index], self.p_keep, index=index, **kwargs)
        else:
            seq = aug.item_rng(self.seed, index, self.epoch).integers(0, 2**32, size=4, dtype=np.uint64)
            item = modelnet_sample(
                self.data[index], self.p_keep, rs=np.random.RandomState(seq.astype(np.uint32)), **kwargs
            )
        label = int(self.labels[index])
        item.update(label=label, category=self.classes[label], index=index)
        return item

    def __repr__(self) -> str:
        return (
            f"ModelNet(split={self.split!r}, overlap={self.overlap!r}, p_keep={self.p_keep}, models={len(self)}, "
            f"root={str(self.root)!r})"
        )

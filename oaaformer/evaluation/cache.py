"""On-disk cache of per-pair network (or FPFH) outputs, so that re-scoring a benchmark with another
estimator or sample count never re-runs the network.

Layout: ``<cache_dir>/<run key>/meta.json`` (what the key was made of, for humans) and
``<cache_dir>/<run key>/pairs/<index>.npz`` (one pair: arrays + a JSON ``meta`` string). The run
key hashes the weights file content (or the untrained-model seed), the resolved model config, the
benchmark, ``--rotated``, the data root and the files under it (:func:`data_fingerprint`: the
cached ground truth must follow a replaced ``gt.info``), the method, the package version and a
fingerprint of the code that computes the outputs (:func:`code_fingerprint`). Writes are atomic
(temporary file + rename), so an interrupted run leaves only complete entries.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from oaaformer.io.atomic import atomic_write

__all__ = ["file_sha256", "code_fingerprint", "data_fingerprint", "run_key", "OutputCache"]


def file_sha256(path: os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's content."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while True:
            block = fh.read(chunk)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


# What the benchmark loaders read (3DMatch, KITTI, ModelNet). Metadata is hashed by content, point
# clouds by size and mtime (cheap to stat, expensive to read). An evaluation's own JSON / CSV
# written into the data root must not change the next run's fingerprint, so other files are skipped.
METADATA_SUFFIXES = (".log", ".info", ".txt", ".pkl")
CLOUD_SUFFIXES = (".h5", ".pth", ".ply", ".pcd", ".bin", ".npy", ".npz")


def data_fingerprint(root: os.PathLike, metadata_bytes: int = 16 << 20, max_files: int = 500_000) -> str:
    """SHA-256 over the dataset files below a root: the content of metadata files up to
    ``metadata_bytes`` (gt.log, gt.info, pkl, poses) and the size and mtime of point clouds and
    larger files. Cached model outputs and ground truth are reused only while this is unchanged,
    so fixing a benchmark file in place (a gt.info entry, say) takes effect. Hidden entries
    (``.eval_cache`` among them) are skipped; beyond ``max_files`` only the count enters."""
    root = Path(root)
    h = hashlib.sha256()
    count = 0
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(filenames):
            suffix = os.path.splitext(name)[1].lower()
            if name.startswith(".") or suffix not in METADATA_SUFFIXES + CLOUD_SUFFIXES:
                continue
            count += 1
            if count > max_files:
                continue
            path = Path(dirpath) / name
            try:
                st = path.stat()
            except OSError:  # a dangling link: its name still counts
                h.update(f"{path.relative_to(root)}\0missing\n".encode())
                continue
            h.update(f"{path.relative_to(root)}\0{st.st_size}\0".encode())
            by_content = suffix in METADATA_SUFFIXES and st.st_size <= metadata_bytes
            h.update(file_sha256(path).encode() if by_content else str(st.st_mtime_ns).encode())
            h.update(b"\n")
    h.update(f"files {count}".encode())
    return h.hexdigest()[:16]


def code_fingerprint(parts=("models", "modules", "data", "ops", "config")) -> str:
    """SHA-256 over the package sources that determine the network's outputs (and the compiled
    core), so that a cache filled by older code is never reused after the code changes."""
    import oaaformer

    pkg = Path(oaaformer.__file__).resolve().parent
    h = hashlib.sha256()
    for part in parts:
        for f in sorted((pkg / part).rglob("*.py")):
            h.update(str(f.relative_to(pkg)).encode())
            h.update(f.read_bytes())
    try:
        from oaaformer import _ext

        h.update(file_sha256(_ext.__file__).encode())
    except ImportError:
        pass
    return h.hexdigest()[:16]


def run_key(material: Mapping[str, Any]) -> str:
    """A short stable hash of a JSON-able mapping (sorted keys)."""
    text = json.dumps(material, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


class OutputCache:
    """Per-pair store for one run key.

    Args:
        root: cache directory (``.eval_cache`` by default, see :mod:`oaaformer.eval`).
        material: what identifies the model outputs (hashed into the run key).
        enabled: when False nothing is read or written (``--no-cache``).
    """

    def __init__(self, root: os.PathLike, material: Mapping[str, Any], enabled: bool = True):
        self.material = dict(material)
        self.key = run_key(self.material)
        self.dir = Path(root) / self.key
        self.enabled = enabled
        self.hits = 0
        self.misses = 0
        self.writes = 0

    def _path(self, index: int) -> Path:
        return self.dir / "pairs" / f"{int(index):06d}.npz"

    def has(self, index: int) -> bool:
        return self.enabled and self._path(index).is_file()

    def load(self, index: int) -> tuple[dict[str, np.ndarray], dict[str, Any]] | None:
        """``(arrays, meta)`` of a cached pair, or None (miss, or an unreadable entry)."""
        if not self.enabled:
            return None
        path = self._path(index)
        if not path.is_file():
            self.misses += 1
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files if k != "__meta__"}
                meta = json.loads(str(z["__meta__"]))
        except Exception:  # corrupt entry (e.g. disk full): recompute it
            self.misses += 1
            return None
        self.hits += 1
        return arrays, meta

    def store(self, index: int, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> None:
        """Write one pair atomically (no-op when disabled)."""
        if not self.enabled:
            return
        path = self._path(index)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta_file = self.dir / "meta.json"
        if not meta_file.is_file():
            with atomic_write(meta_file, "w", prefix=".tmp_", suffix="") as fh:
                fh.write(json.dumps(self.material, indent=1, sort_keys=True, default=str))
        payload = {k: np.asarray(v) for k, v in arrays.items()}
        payload["__meta__"] = np.asarray(json.dumps(dict(meta), default=_json_default))
        with atomic_write(path, "wb", prefix=".tmp_", suffix=".npz") as fh:
            np.savez(fh, **payload)
        self.writes += 1

    def stats(self) -> dict[str, Any]:
        return {
            "dir": str(self.dir),
            "key": self.key,
            "enabled": self.enabled,
            "hits": self.hits,
            "misses": self.misses,
            "writes": self.writes,
        }


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"OutputCache.store: meta value of type {type(obj).__name__} is not JSON-able")

"""Readers and writers for the on-disk formats of the registration benchmarks.

* 3DMatch ``gt.log`` (blocks of 5 lines: ``id0 id1 n`` + 4x4 matrix mapping fragment id1 into
  fragment id0's frame), ``gt.info`` (blocks of 7 lines: header + 6x6 information matrix) and
  ``gt_overlap.log`` (``id0,id1,overlap`` lines);
* pair metadata ``.pkl`` files: GeoTransformer's (list of dicts) and Predator's (dict of lists)
  for 3DMatch, GeoTransformer's for KITTI;
* fragments (``.pth`` = ``torch.save``d numpy array), KITTI velodyne ``.bin``, ``poses/XX.txt``
  and ``calib.txt``.

Every parse error names the file, the 1-based line number and what was expected. Missing files
raise ``FileNotFoundError`` naming the expected path.
"""

from __future__ import annotations

import pickle
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

PathLike = str | Path

__all__ = [
    "PairMatrices",
    "read_gt_log",
    "write_gt_log",
    "read_gt_info",
    "write_gt_info",
    "read_gt_overlap",
    "write_gt_overlap",
    "read_3dmatch_metadata",
    "read_geotr_3dmatch_pkl",
    "read_predator_3dmatch_pkl",
    "read_geotr_kitti_pkl",
    "write_geotr_kitti_pkl",
    "load_fragment",
    "read_velodyne_bin",
    "read_kitti_poses",
    "read_kitti_calib",
]


class PairMatrices(NamedTuple):
    """Content of a ``gt.log`` (``matrices (K,4,4)``) or ``gt.info`` (``matrices (K,6,6)``).

    ``pairs (K,2) int64`` holds ``[id0, id1]`` per entry (id0 = reference/target fragment,
    id1 = source), ``num_fragments (K,) int64`` the third header field, all float64 matrices.
    """

    pairs: np.ndarray
    num_fragments: np.ndarray
    matrices: np.ndarray

    def lookup(self) -> dict[tuple, int]:
        """``{(id0, id1): entry index}``."""
        return {(int(a), int(b)): k for k, (a, b) in enumerate(self.pairs)}


def _require_file(func: str, path: PathLike, what: str) -> Path:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{func}: expected {what} at {path}, but it does not exist")
    return path


def _numbered_lines(func: str, path: Path) -> list[tuple]:
    """Non-blank lines of a text file as ``(1-based line number, stripped text)``."""
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ValueError(f"{func}: {path} is not a text file") from None
    return [(i + 1, ln.strip()) for i, ln in enumerate(text.splitlines()) if ln.strip()]


def _parse_floats(func: str, path: Path, lineno: int, text: str, count: int, what: str) -> list[float]:
    fields = text.replace(",", " ").split()
    try:
        values = [float(f) for f in fields]
    except ValueError:
        values = None
    if values is None or len(values) != count or not all(np.isfinite(values)):
        raise ValueError(f"{func}: {path}:{lineno}: expected {count} finite numbers ({what}), got {text!r}")
    return values


def _parse_header(func: str, path: Path, lineno: int, text: str, block: int) -> list[int]:
    fields = text.split()
    try:
        ids = [int(f) for f in fields]
    except ValueError:
        ids = None
    if ids is None or len(ids) != 3 or min(ids) < 0:
        raise ValueError(
            f"{func}: {path}:{lineno}: expected a header 'id0 id1 n_fragments' "
            f"(3 non-negative integers) starting block {block}, got {text!r}"
        )
    return ids


def _read_blocks(func: str, path: PathLike, size: int, what: str) -> PairMatrices:
    path = _require_file(func, path, what)
    lines = _numbered_lines(func, path)
    rows_per_block = size
    if len(lines) % (rows_per_block + 1):
        # locate the first block that is cut short, for a precise message
        lineno = lines[-1][0] if lines else 1
        raise ValueError(
            f"{func}: {path}:{lineno}: expected blocks of {rows_per_block + 1} lines "
            f"(header + {rows_per_block} matrix rows), got {len(lines)} non-blank lines "
            f"(file truncated?)"
        )
    n = len(lines) // (rows_per_block + 1)
    pairs = np.zeros((n, 2), np.int64)
    nfrag = np.zeros((n,), np.int64)
    mats = np.zeros((n, size, size), np.float64)
    for k in range(n):
        base = k * (rows_per_block + 1)
        lineno, text = lines[base]
        ids = _parse_header(func, path, lineno, text, k)
        pairs[k] = ids[:2]
        nfrag[k] = ids[2]
        for r in range(rows_per_block):
            lineno, text = lines[base + 1 + r]
            mats[k, r] = _parse_floats(
                func, path, lineno, text, size, f"row {r} of the {size}x{size} matrix of pair {ids[0]} {ids[1]}"
            )
    return PairMatrices(pairs, nfrag, mats)


def _write_blocks(path: PathLike, pairs, num_fragments, matrices, size: int) -> None:
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    matrices = np.asarray(matrices, np.float64).reshape(-1, size, size)
    nfrag = np.broadcast_to(np.asarray(num_fragments, np.int64), (len(pairs),))
    if len(matrices) != len(pairs):
        raise ValueError(f"write: matrices expected {len(pairs)} entries (one per pair), got {len(matrices)}")
    out = []
    for (a, b), n, m in zip(pairs, nfrag, matrices):
        out.append(f"{a}\t{b}\t{n}")
        for row in m:  # repr() is the shortest string that reads back to the same float64
            out.append("\t".join(repr(float(v)) for v in row))
    Path(path).write_text("\n".join(out) + "\n")


def read_gt_log(path: PathLike) -> PairMatrices:
    """Read a 3DMatch ``gt.log``: ``matrices (K,4,4) float64`` maps fragment id1 (source) into
    fragment id0 (reference) — the package's src -> ref convention."""
    return _read_blocks("read_gt_log", path, 4, "a gt.log file")


def write_gt_log(path: PathLike, pairs, num_fragments, matrices) -> None:
    """Write ``pairs (K,2)``, ``num_fragments`` (scalar or (K,)), ``matrices (K,4,4)`` as gt.log."""
    _write_blocks(path, pairs, num_fragments, matrices, 4)


def read_gt_info(path: PathLike) -> PairMatrices:
    """Read a 3DMatch ``gt.info``: ``matrices (K,6,6) float64`` information matrices, translation
    block first; ``[k,0,0]`` is the correspondence count used as the RMSE normaliser."""
    return _read_blocks("read_gt_info", path, 6, "a gt.info file")


def write_gt_info(path: PathLike, pairs, num_fragments, matrices) -> None:
    """Write ``pairs (K,2)``, ``num_fragments``, ``matrices (K,6,6)`` as gt.info."""
    _write_blocks(path, pairs, num_fragments, matrices, 6)


def read_gt_overlap(path: PathLike) -> tuple:
    """Read ``gt_overlap.log`` lines ``id0,id1,overlap`` -> ``(pairs (K,2) int64, overlap (K,) float64)``."""
    func = "read_gt_overlap"
    path = _require_file(func, path, "a gt_overlap.log file")
    pairs, values = [], []
    for lineno, text in _numbered_lines(func, path):
        fields = text.replace(",", " ").split()
        try:
            a, b, v = int(fields[0]), int(fields[1]), float(fields[2])
            ok = len(fields) == 3 and a >= 0 and b >= 0 and np.isfinite(v)
        except (ValueError, IndexError):
            ok = False
        if not ok:
            raise ValueError(f"{func}: {path}:{lineno}: expected 'id0,id1,overlap', got {text!r}")
        pairs.append((a, b))
        values.append(v)
    return np.asarray(pairs, np.int64).reshape(-1, 2), np.asarray(values, np.float64)


def write_gt_overlap(path: PathLike, pairs, overlap) -> None:
    """Write ``id0,id1,overlap`` lines."""
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    overlap = np.asarray(overlap, np.float64).reshape(-1)
    Path(path).write_text("".join(f"{a},{b},{float(v)!r}\n" for (a, b), v in zip(pairs, overlap)))


# ---------------------------------------------------------------------------------------------
# pickled pair metadata


def _load_pickle(func: str, path: PathLike, what: str):
    """Unpickle admitting only plain data (lists, dicts, tuples of strings, numbers and numeric
    numpy arrays): a file that would run code is refused and nothing from it runs."""
    from oaaformer.io.safe_pickle import UnreadableFileError, load_pickle

    path = _require_file(func, path, what)
    try:
        return load_pickle(path, caller=func, what=what)
    except UnreadableFileError as exc:  # corrupt or truncated pickle
        raise ValueError(f"{func}: {path} is not a readable pickle ({what}): {exc.detail}") from None


def _rigid(func: str, path: Path, k: int, rot, trans) -> np.ndarray:
    rot = np.asarray(rot, np.float64)
    trans = np.asarray(trans, np.float64).reshape(-1)
    if rot.shape != (3, 3) or trans.shape != (3,):
        raise ValueError(
            f"{func}: {path}: entry {k}: expected rotation (3,3) and translation (3,), "
            f"got {rot.shape} and {trans.shape}"
        )
    T = np.eye(4)
    T[:3, :3] = rot
    T[:3, 3] = trans
    return T


def _scene_and_frame(func: str, path: Path, k: int, rel: str) -> tuple:
    """``'test/<scene>/cloud_bin_<i>.pth'`` -> ``(scene, i)``."""
    parts = str(rel).replace("\\", "/").split("/")
    stem = parts[-1]
    if len(parts) < 2 or not stem.startswith("cloud_bin_") or not stem.endswith(".pth"):
        raise ValueError(
            f"{func}: {path}: entry {k}: expected a fragment path like 'test/<scene>/cloud_bin_<i>.pth', got {rel!r}"
        )
    try:
        frame = int(stem[len("cloud_bin_") : -len(".pth")])
    except ValueError:
        raise ValueError(f"{func}: {path}: entry {k}: expected an integer fragment id in {rel!r}") from None
    return parts[-2], frame


def read_geotr_3dmatch_pkl(path: PathLike) -> list[dict]:
    """GeoTransformer 3DMatch metadata (list of dicts with scene_name, frag_id0, frag_id1, pcd0,
    pcd1, rotation, translation, overlap; pcd1 -> pcd0) as normalised records:
    ``{scene, ref_frame, src_frame, ref_path, src_path, transform (4,4) f64, overlap}``."""
    func = "read_geotr_3dmatch_pkl"
    path = Path(path)
    data = _load_pickle(func, path, "GeoTransformer 3DMatch metadata")
    return _geotr_3dmatch_records(func, path, data)


def _checked_dicts(func: str, path: Path, data, keys: Sequence[str]) -> Iterator[dict]:
    """The entries of ``data``, which must be a list of dicts, each checked to hold ``keys``."""
    if not isinstance(data, list):
        raise ValueError(f"{func}: {path}: expected a list of dicts, got {type(data).__name__}")
    for k, d in enumerate(data):
        missing = [key for key in keys if not isinstance(d, dict) or key not in d]
        if missing:
            raise ValueError(f"{func}: {path}: entry {k}: expected keys {list(keys)}, missing {missing}")
        yield d


def _geotr_3dmatch_records(func: str, path: Path, data) -> list[dict]:
    keys = ("scene_name", "frag_id0", "frag_id1", "pcd0", "pcd1", "rotation", "translation")
    out = []
    for k, d in enumerate(_checked_dicts(func, path, data, keys)):
        out.append(
            dict(
                scene=str(d["scene_name"]),
                ref_frame=int(d["frag_id0"]),
                src_frame=int(d["frag_id1"]),
                ref_path=str(d["pcd0"]),
                src_path=str(d["pcd1"]),
                transform=_rigid(func, path, k, d["rotation"], d["translation"]),
                overlap=float(d.get("overlap", np.nan)),
            )
        )
    return out


def read_predator_3dmatch_pkl(path: PathLike) -> list[dict]:
    """Predator 3DMatch metadata (dict of parallel lists src, tgt, rot, trans, overlap; src -> tgt)
    as the same records as :func:`read_geotr_3dmatch_pkl` (ref = tgt, src = src)."""
    func = "read_predator_3dmatch_pkl"
    path = Path(path)
    data = _load_pickle(func, path, "Predator 3DMatch metadata")
    return _predator_3dmatch_records(func, path, data)


def _predator_3dmatch_records(func: str, path: Path, data) -> list[dict]:
    keys = ("src", "tgt", "rot", "trans")
    if not isinstance(data, dict) or any(k not in data for k in keys):
        got = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise ValueError(f"{func}: {path}: expected a dict with keys {list(keys)} (+ overlap), got {got}")
    n = len(data["src"])
    for key in keys + (("overlap",) if "overlap" in data else ()):
        if len(data[key]) != n:
            raise ValueError(f"{func}: {path}: expected {n} entries in {key!r} (as in 'src'), got {len(data[key])}")
    out = []
    for k in range(n):
        scene, src_frame = _scene_and_frame(func, path, k, data["src"][k])
        _, ref_frame = _scene_and_frame(func, path, k, data["tgt"][k])
        ov = float(data["overlap"][k]) if "overlap" in data else float("nan")
        out.append(
            dict(
                scene=scene,
                ref_frame=ref_frame,
                src_frame=src_frame,
                ref_path=str(data["tgt"][k]),
                src_path=str(data["src"][k]),
                transform=_rigid(func, path, k, data["rot"][k], data["trans"][k]),
                overlap=ov,
            )
        )
    return out


def read_3dmatch_metadata(path: PathLike) -> list[dict]:
    """Either pkl format (detected from the content) as normalised records."""
    func = "read_3dmatch_metadata"
    path = Path(path)
    data = _load_pickle(func, path, "3DMatch pair metadata (GeoTransformer or Predator pkl)")
    if isinstance(data, dict):
        return _predator_3dmatch_records(func, path, data)
    return _geotr_3dmatch_records(func, path, data)


def read_geotr_kitti_pkl(path: PathLike) -> list[dict]:
    """GeoTransformer KITTI metadata (list of dicts seq_id, frame0 = ref (later), frame1 = src,
    transform (4,4) src -> ref, pcd0, pcd1) as records
    ``{seq, ref_frame, src_frame, transform (4,4) f64, ref_path, src_path}``."""
    func = "read_geotr_kitti_pkl"
    path = Path(path)
    data = _load_pickle(func, path, "GeoTransformer KITTI metadata")
    keys = ("seq_id", "frame0", "frame1", "transform")
    out = []
    for k, d in enumerate(_checked_dicts(func, path, data, keys)):
        T = np.asarray(d["transform"], np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"{func}: {path}: entry {k}: expected transform (4,4), got {T.shape}")
        out.append(
            dict(
                seq=int(d["seq_id"]),
                ref_frame=int(d["frame0"]),
                src_frame=int(d["frame1"]),
                transform=T,
                ref_path=str(d.get("pcd0", "")),
                src_path=str(d.get("pcd1", "")),
            )
        )
    return out


def write_geotr_kitti_pkl(path: PathLike, records: Sequence[dict]) -> None:
    """Write records (as returned by :func:`read_geotr_kitti_pkl`) in GeoTransformer's format."""
    data = [
        dict(
            seq_id=int(r["seq"]),
            frame0=int(r["ref_frame"]),
            frame1=int(r["src_frame"]),
            transform=np.asarray(r["transform"], np.float64),
            pcd0=r.get("ref_path") or f"downsampled/{int(r['seq']):02d}/{int(r['ref_frame']):06d}.npy",
            pcd1=r.get("src_path") or f"downsampled/{int(r['seq']):02d}/{int(r['src_frame']):06d}.npy",
        )
        for r in records
    ]
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        pickle.dump(data, fh)
    tmp.replace(path)  # atomic: a half-written cache is never read


# ---------------------------------------------------------------------------------------------
# point files


def _as_points(func: str, path: Path, arr, what: str) -> np.ndarray:
    try:
        import torch

        if isinstance(arr, torch.Tensor):
            arr = arr.detach().cpu().numpy()
    except ImportError:  # pragma: no cover
        pass
    arr = np.asarray(arr) if isinstance(arr, (np.ndarray, list)) else arr
    if not isinstance(arr, np.ndarray) or arr.ndim != 2 or arr.shape[1] < 3 or arr.dtype.kind not in "fiu":
        shape = getattr(arr, "shape", None)
        raise ValueError(
            f"{func}: {path}: expected {what} (N,3) numeric array, got "
            f"{type(arr).__name__}{'' if shape is None else ' of shape ' + str(tuple(shape))}"
        )
    pts = np.ascontiguousarray(arr[:, :3], dtype=np.float32)
    if not np.isfinite(pts).all():
        raise ValueError(f"{func}: {path}: expected finite coordinates, found NaN/Inf")
    return pts


def load_fragment(path: PathLike) -> np.ndarray:
    """Load a point file as ``(N,3) float32``: ``.pth`` (``torch.save`` of a numpy/torch (N,3)
    array, read by the restricted unpickler: numeric arrays only), ``.npy`` (no pickles), ``.bin``
    (KITTI velodyne) or ``.ply`` (:func:`oaaformer.io.read_points`: numpy, no Open3D).

    Raises:
        UnsafeFileError: the ``.pth`` holds other pickled objects (nothing from it runs).
        ValueError: corrupt file or not an (N,3) numeric array; FileNotFoundError: missing file.
    """
    from oaaformer.io.safe_pickle import UnreadableFileError, UnsafeFileError

    func = "load_fragment"
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{func}: expected {path}, but it does not exist")
    suffix = path.suffix.lower()
    if suffix == ".bin":
        return read_velodyne_bin(path)
    try:
        if suffix == ".pth":
            from oaaformer.io.safe_pickle import torch_load

            arr = torch_load(path, caller=func, what="a saved (N,3) point array")
        elif suffix == ".npy":
            arr = np.load(path, allow_pickle=False)
        elif suffix == ".ply":
            from oaaformer.io import read_points

            arr = read_points(path)
        else:
            raise ValueError(f"{func}: {path}: expected a .pth, .npy, .bin or .ply file, got suffix {suffix!r}")
    except UnsafeFileError:  # names the file and what was refused; nothing from it ran
        raise
    except UnreadableFileError as exc:
        raise ValueError(f"{func}: {path} is corrupt: expected a saved (N,3) point array ({exc.detail})") from None
    except ValueError as exc:
        if str(exc).startswith(func):
            raise
        raise ValueError(
            f"{func}: {path} is corrupt: expected a saved (N,3) point array ({type(exc).__name__}: {exc})"
        ) from None
    except Exception as exc:
        raise ValueError(
            f"{func}: {path} is corrupt: expected a saved (N,3) point array ({type(exc).__name__}: {exc})"
        ) from None
    return _as_points(func, path, arr, "a point")


def read_velodyne_bin(path: PathLike) -> np.ndarray:
    """KITTI ``NNNNNN.bin`` (float32 x, y, z, reflectance) -> ``(N,3) float32`` (reflectance dropped)."""
    func = "read_velodyne_bin"
    path = _require_file(func, path, "a KITTI velodyne scan")
    raw = np.fromfile(path, dtype="<f4")
    if raw.size % 4:
        raise ValueError(
            f"{func}: {path}: expected float32 x,y,z,reflectance records (size a multiple "
            f"of 16 bytes), got {path.stat().st_size} bytes"
        )
    return _as_points(func, path, raw.reshape(-1, 4), "a velodyne")


def read_kitti_poses(path: PathLike) -> np.ndarray:
    """``poses/XX.txt`` (12 floats per line, row-major 3x4 ``T_w_cam0``) -> ``(F,4,4) float64``."""
    func = "read_kitti_poses"
    path = _require_file(func, path, "a KITTI poses file")
    lines = _numbered_lines(func, path)
    poses = np.tile(np.eye(4), (len(lines), 1, 1))
    for k, (lineno, text) in enumerate(lines):
        poses[k, :3, :] = np.asarray(_parse_floats(func, path, lineno, text, 12, f"3x4 pose of frame {k}")).reshape(
            3, 4
        )
    return poses


def read_kitti_calib(path: PathLike) -> dict[str, np.ndarray]:
    """``calib.txt`` (``KEY: 12 floats`` lines) -> ``{key: (4,4) float64}`` (P0..P3, Tr)."""
    func = "read_kitti_calib"
    path = _require_file(func, path, "a KITTI calib.txt file")
    out = {}
    for lineno, text in _numbered_lines(func, path):
        key, sep, rest = text.partition(":")
        if not sep:
            raise ValueError(f"{func}: {path}:{lineno}: expected 'KEY: 12 numbers', got {text!r}")
        M = np.eye(4)
        M[:3, :] = np.asarray(_parse_floats(func, path, lineno, rest, 12, f"3x4 matrix {key.strip()}")).reshape(3, 4)
        out[key.strip()] = M
    return out

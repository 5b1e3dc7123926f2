"""Point cloud file I/O: one reader for every format the package meets, with checks at the boundary.

Readers return ``(N, 3) float64`` arrays (the file's own precision is kept; the model casts to
float32 later, after the API has centred the coordinates). Supported:

- ``.ply`` (ascii, binary little/big endian), ``.pcd`` (ascii, binary, binary_compressed): the
  numpy readers of :mod:`.plypcd` (no Open3D);
- ``.xyz``, ``.txt``, ``.csv``: whitespace/comma separated text, first three columns x, y, z;
- ``.npy``: an ``(N, 3+)`` array; ``.npz``: the key ``points`` (or ``xyz``, ``pcd``, or the only array);
- ``.pth``/``.pt``: a ``torch.save``d ``(N, 3+)`` numpy array or tensor (3DMatch fragments from
  Predator/GeoTransformer/RegTR), or a dict holding one under ``points``, read with the restricted
  unpickler of :mod:`.safe_pickle` (numbers and numeric arrays only: a file that would run code
  is refused);
- ``.bin``: KITTI Velodyne scans, little-endian ``float32 (N, 4)`` = x, y, z, reflectance.

Every problem raises :class:`PointCloudFileError` (a ``ValueError``) or ``FileNotFoundError`` with
one readable line naming the file, what was expected and what was found.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .safe_pickle import UnsafeFileError

PathLike = str | os.PathLike

READ_EXTENSIONS = (".ply", ".pcd", ".xyz", ".txt", ".csv", ".npy", ".npz", ".pth", ".pt", ".bin")
WRITE_EXTENSIONS = (".ply", ".npy")
_NPZ_KEYS = ("points", "xyz", "pcd", "point_cloud", "coords")


class PointCloudError(ValueError):
    """Points that cannot be used: wrong shape, dtype, no points, NaN/Inf."""


class PointCloudFileError(PointCloudError):
    """A point cloud file exists but cannot be used (format, shape or values)."""


class UnsafePointCloudFileError(PointCloudFileError, UnsafeFileError):
    """A ``.pth``/``.pt`` point file holds pickled objects other than numbers and arrays; it was
    refused and nothing from it ran."""


def _ext(path: Path) -> str:
    return path.suffix.lower()


def read_points(path: PathLike, *, columns: int = 3) -> np.ndarray:
    """Read the xyz coordinates of a point cloud file.

    Args:
        path: file with one of :data:`READ_EXTENSIONS`.
        columns: number of leading columns returned (3: xyz). Extra columns (colours, normals,
            reflectance) are dropped.

    Returns:
        ``(N, 3) float64`` array, N >= 1, all values finite.

    Raises:
        FileNotFoundError: the path does not exist.
        PointCloudFileError: directory, empty file, unsupported extension, unreadable content,
            fewer than 3 columns, no points, NaN/Inf values.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"read_points: point cloud file {str(path)!r} does not exist")
    if path.is_dir():
        raise PointCloudFileError(f"read_points: {str(path)!r} is a directory, expected a point cloud file")
    ext = _ext(path)
    if ext not in READ_EXTENSIONS:
        raise PointCloudFileError(
            f"read_points: unsupported file extension {ext or '(none)'!r} of {str(path)!r}; "
            f"expected one of {', '.join(READ_EXTENSIONS)}"
        )
    if path.stat().st_size == 0:
        raise PointCloudFileError(f"read_points: {str(path)!r} is empty (0 bytes)")
    reader = {
        ".ply": _read_ply,
        ".pcd": _read_pcd,
        ".xyz": _read_text,
        ".txt": _read_text,
        ".csv": _read_text,
        ".npy": _read_npy,
        ".npz": _read_npz,
        ".pth": _read_torch,
        ".pt": _read_torch,
        ".bin": _read_kitti_bin,
    }[ext]
    points = reader(path)
    try:
        return check_points(points, f"read_points: {str(path)!r}", columns=columns)
    except PointCloudError as exc:
        raise PointCloudFileError(str(exc)) from None


def check_points(points, what: str = "points", *, columns: int = 3) -> np.ndarray:
    """Validate an array of points and return its first ``columns`` columns as float64.

    Args:
        points: array-like ``(N, C)`` with ``C >= columns``.
        what: prefix for error messages (``"<func>: <arg>"``).

    Returns:
        ``(N, columns) float64`` C-contiguous array (a copy unless the input already was one).

    Raises:
        PointCloudError: not numeric, not 2-D, fewer than ``columns`` columns, no rows, NaN/Inf.
    """
    arr = np.asarray(points)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise PointCloudError(f"{what} must hold numbers, got dtype {arr.dtype}")
    if arr.ndim != 2:
        raise PointCloudError(f"{what} must be an (N, 3) array of points, got shape {tuple(arr.shape)}")
    if arr.shape[1] < columns:
        raise PointCloudError(f"{what} has {arr.shape[1]} column(s), expected at least {columns} (x y z)")
    if arr.shape[0] == 0:
        raise PointCloudError(f"{what} holds no points")
    arr = np.ascontiguousarray(arr[:, :columns], dtype=np.float64)
    finite = np.isfinite(arr)
    if not finite.all():
        bad = int((~finite.all(axis=1)).sum())
        first = int(np.flatnonzero(~finite.all(axis=1))[0])
        raise PointCloudError(
            f"{what} has {bad} point(s) with NaN/Inf coordinates (first at row {first}); remove them first"
        )
    return arr


def _read_ply(path: Path) -> np.ndarray:
    from .plypcd import read_ply  # numpy only: no Open3D

    return read_ply(path)


def _read_pcd(path: Path) -> np.ndarray:
    from .plypcd import read_pcd

    return read_pcd(path)


def _read_text(path: Path) -> np.ndarray:
    text = path.read_text(errors="replace")
    delimiter = "," if (path.suffix.lower() == ".csv" or ("," in text.split("\n", 1)[0])) else None
    rows = []
    width = None
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith(("#", "//")):
            continue
        parts = line.split(delimiter) if delimiter else line.split()
        try:
            values = [float(p) for p in parts if p.strip() != ""]
        except ValueError:
            if not rows:  # allow one header line such as "x y z"
                continue
            raise PointCloudFileError(
                f"read_points: {str(path)!r} line {lineno} is not numeric: {line[:60]!r}"
            ) from None
        if width is None:
            width = len(values)
        elif len(values) != width:
            raise PointCloudFileError(
                f"read_points: {str(path)!r} line {lineno} has {len(values)} column(s), the first data line has {width}"
            )
        rows.append(values)
    if not rows:
        raise PointCloudFileError(f"read_points: {str(path)!r} holds no numeric rows")
    return np.asarray(rows, dtype=np.float64)


def _read_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise PointCloudFileError(f"read_points: {str(path)!r} is not a readable .npy array ({exc})") from None


def _read_npz(path: Path) -> np.ndarray:
    try:
        with np.load(path, allow_pickle=False) as data:
            keys = list(data.keys())
            for key in _NPZ_KEYS:
                if key in data:
                    return data[key]
            if len(keys) == 1:
                return data[keys[0]]
    except (ValueError, OSError, EOFError) as exc:
        raise PointCloudFileError(f"read_points: {str(path)!r} is not a readable .npz archive ({exc})") from None
    raise PointCloudFileError(
        f"read_points: {str(path)!r} holds arrays {keys}; expected one named {' or '.join(_NPZ_KEYS[:3])}"
    )


def _read_torch(path: Path) -> np.ndarray:
    import torch  # torch is a core dependency; imported here to keep `oaaformer.io` light

    from .safe_pickle import UnreadableFileError, torch_load

    try:
        obj = torch_load(path, caller="read_points", what="a torch-saved point array")
    except UnsafeFileError as exc:  # names the file and what was refused; nothing from it ran
        raise UnsafePointCloudFileError(str(exc)) from None
    except UnreadableFileError as exc:
        raise PointCloudFileError(f"read_points: {str(path)!r} is not a readable torch file ({exc.detail})") from None
    if isinstance(obj, dict):
        for key in _NPZ_KEYS:
            if key in obj:
                obj = obj[key]
                break
        else:
            raise PointCloudFileError(
                f"read_points: {str(path)!r} holds a dict with keys {sorted(map(str, obj))[:8]}; "
                f"expected an (N, 3) array or a dict with key 'points'"
            )
    if isinstance(obj, torch.Tensor):
        obj = obj.detach().cpu().numpy()
    if not isinstance(obj, np.ndarray):
        raise PointCloudFileError(
            f"read_points: {str(path)!r} holds a {type(obj).__name__}, expected an (N, 3) array or tensor"
        )
    return obj


def _read_kitti_bin(path: Path) -> np.ndarray:
    size = path.stat().st_size
    if size % 16 != 0:
        raise PointCloudFileError(
            f"read_points: {str(path)!r} has {size} bytes, not a multiple of 16; expected a KITTI "
            f"Velodyne scan (float32 x, y, z, reflectance per point)"
        )
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)[:, :3]


def write_points(path: PathLike, points, *, overwrite: bool = False) -> Path:
    """Write points to ``.ply`` (binary little-endian, float32 x y z) or ``.npy`` (as given, float).

    Args:
        path: destination with extension ``.ply`` or ``.npy``.
        points: ``(N, 3)`` array-like (numpy or torch), finite.
        overwrite: replace an existing file (default: refuse with ``FileExistsError``).

    Returns:
        The path written. The file appears atomically (temporary file + rename).
    """
    path = Path(path)
    ext = _ext(path)
    if ext not in WRITE_EXTENSIONS:
        raise PointCloudFileError(
            f"write_points: unsupported output extension {ext or '(none)'!r} of {str(path)!r}; "
            f"expected one of {', '.join(WRITE_EXTENSIONS)}"
        )
    if hasattr(points, "detach"):
        points = points.detach().cpu().numpy()
    arr = check_points(points, "write_points: points")
    if path.exists() and not overwrite:
        raise FileExistsError(f"write_points: {str(path)!r} exists; pass overwrite=True (CLI: --force) to replace it")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            if ext == ".npy":
                np.save(fh, arr)
            else:
                xyz = np.ascontiguousarray(arr, dtype="<f4")
                header = (
                    "ply\nformat binary_little_endian 1.0\ncomment written by oaaformer\n"
                    f"element vertex {len(xyz)}\nproperty float x\nproperty float y\n"
                    "property float z\nend_header\n"
                )
                fh.write(header.encode("ascii"))
                fh.write(xyz.tobytes())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path

"""Header checks for PLY and PCD files: what the header declares against what the file holds.

A file that ends before the points its header declares is caught here, before its data is read
(Open3D, for one, returns the declared count padded with uninitialised memory). Each check
returns the declared point count and raises :class:`PointCloudFileError` naming the file, the
declared count and the count the file has data for; :mod:`.plypcd` then reads the data.
"""

from __future__ import annotations

import struct
from pathlib import Path

from .points import PointCloudFileError

__all__ = ["check_ply", "check_pcd"]

_HEAD_BYTES = 65536
_PLY_SIZES = {
    "char": 1,
    "uchar": 1,
    "int8": 1,
    "uint8": 1,
    "short": 2,
    "ushort": 2,
    "int16": 2,
    "uint16": 2,
    "int": 4,
    "uint": 4,
    "int32": 4,
    "uint32": 4,
    "float": 4,
    "float32": 4,
    "double": 8,
    "float64": 8,
}


def _data_rows(data: bytes) -> list[bytes]:
    """Non-blank lines of a text body."""
    return [line for line in data.splitlines() if line.strip()]


def _ply_elements(header: list[str]) -> list[tuple[str, int, list]]:
    """``[(name, count, [property type or None for list properties, ...]), ...]`` in file order."""
    elements = []
    for line in header:
        parts = line.split()
        if parts[:1] == ["element"] and len(parts) == 3 and parts[2].isdigit():
            elements.append((parts[1], int(parts[2]), []))
        elif parts[:1] == ["property"] and elements:
            elements[-1][2].append(None if parts[1:2] == ["list"] else parts[1] if len(parts) >= 3 else "?")
    return elements


def check_ply(path: Path) -> int:
    """The vertex count a PLY header declares, after checking the file holds that many vertices.

    Raises:
        PointCloudFileError: not a PLY file, malformed header, no x/y/z, zero vertices, or fewer
            vertex rows (ASCII) / bytes (binary) than declared.
    """
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(_HEAD_BYTES)
    if not head.startswith(b"ply") or head[3:4] not in (b"\n", b"\r"):
        raise PointCloudFileError(f"read_points: {str(path)!r} is not a PLY file (it does not start with 'ply')")
    if b"end_header" not in head:
        raise PointCloudFileError(f"read_points: {str(path)!r} has a truncated or malformed PLY header (no end_header)")
    end = head.index(b"end_header")
    header = head[:end].decode("ascii", errors="replace").splitlines()
    counts = [line.split() for line in header if line.startswith("element vertex")]
    if not counts or len(counts[0]) != 3 or not counts[0][2].isdigit():
        raise PointCloudFileError(f"read_points: {str(path)!r} PLY header has no 'element vertex <count>' line")
    declared = int(counts[0][2])
    if declared == 0:
        raise PointCloudFileError(f"read_points: {str(path)!r} holds no points (element vertex 0)")
    names = [line.split()[-1] for line in header if line.startswith("property")]
    if not {"x", "y", "z"} <= set(names):
        raise PointCloudFileError(
            f"read_points: {str(path)!r} PLY vertices lack x, y, z properties (found {names[:8]})"
        )
    offset = end + len(b"end_header")
    offset += 2 if head[offset : offset + 2] == b"\r\n" else 1
    fmt = next((line.split()[1] for line in header if line.startswith("format") and len(line.split()) > 1), "")
    elements = _ply_elements(header)
    names_in_order = [e[0] for e in elements]
    before = elements[: names_in_order.index("vertex")] if "vertex" in names_in_order else []
    vertex = elements[names_in_order.index("vertex")] if "vertex" in names_in_order else None
    if vertex is None or any(t is None for _, _, props in before + [vertex] for t in props):
        return declared  # list properties before the vertices: their size is not known up front
    if fmt == "ascii":
        with open(path, "rb") as fh:
            fh.seek(offset)
            rows = len(_data_rows(fh.read())) - sum(count for _, count, _ in before)
        unit = "rows"
    elif fmt.startswith("binary"):
        if any(t not in _PLY_SIZES for _, _, props in before + [vertex] for t in props):
            return declared
        skip = sum(count * sum(_PLY_SIZES[t] for t in props) for _, count, props in before)
        row = sum(_PLY_SIZES[t] for t in vertex[2])
        rows = max(size - offset - skip, 0) // row if row else declared
        unit = "vertices' worth of bytes"
    else:
        return declared
    if rows < declared:
        raise PointCloudFileError(
            f"read_points: {str(path)!r} is truncated or corrupt: its header declares {declared} vertices, "
            f"but the file holds only {max(rows, 0)} {unit}"
        )
    return declared


def _pcd_header(head: bytes) -> tuple[dict | None, int]:
    """``({KEY: [values]}, offset of the data)``; the header ends with its DATA line. ``(None, 0)``
    when there is no DATA line in ``head``."""
    fields, pos = {}, 0
    while True:
        nl = head.find(b"\n", pos)
        if nl < 0:
            return None, 0
        line = head[pos:nl].decode("ascii", errors="replace").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        fields[key.upper()] = values
        if key.upper() == "DATA":
            return fields, pos


def _pcd_ints(path: Path, fields: dict, key: str, default=None) -> list[int]:
    values = fields.get(key, default)
    if values is None:
        raise PointCloudFileError(f"read_points: {str(path)!r} PCD header has no {key} line")
    try:
        return [int(v) for v in values]
    except ValueError:
        raise PointCloudFileError(
            f"read_points: {str(path)!r} PCD header line {key} must hold integers, got {' '.join(values)[:60]!r}"
        ) from None


def check_pcd(path: Path) -> int | None:
    """The point count a PCD header declares (``POINTS``, else ``WIDTH * HEIGHT``), after checking
    the file holds that many points: data rows (``DATA ascii``) or bytes (``binary``,
    ``binary_compressed``). None when the file has no PCD header at all (left to Open3D, which
    then reads no points).

    Raises:
        PointCloudFileError: malformed header, no x/y/z, zero points, or less data than declared.
    """
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(_HEAD_BYTES)
    fields, offset = _pcd_header(head)
    if fields is None:
        return None
    names = fields.get("FIELDS", [])
    if not {"x", "y", "z"} <= set(names):
        raise PointCloudFileError(f"read_points: {str(path)!r} PCD fields lack x, y, z (found {names[:8]})")
    sizes = _pcd_ints(path, fields, "SIZE")
    counts = _pcd_ints(path, fields, "COUNT", ["1"] * len(names))
    if not (len(sizes) == len(counts) == len(names)):
        raise PointCloudFileError(
            f"read_points: {str(path)!r} PCD header lists {len(names)} FIELDS but "
            f"{len(sizes)} SIZE and {len(counts)} COUNT values"
        )
    if "POINTS" in fields:
        declared = _pcd_ints(path, fields, "POINTS")[0] if fields["POINTS"] else -1
    else:
        declared = _pcd_ints(path, fields, "WIDTH")[0] * _pcd_ints(path, fields, "HEIGHT", ["1"])[0]
    if declared == 0:
        raise PointCloudFileError(f"read_points: {str(path)!r} holds no points (POINTS 0)")
    if declared < 0:
        raise PointCloudFileError(f"read_points: {str(path)!r} PCD header line POINTS must hold a count")
    kind = (fields["DATA"] or [""])[0].lower()
    point_bytes = sum(s * c for s, c in zip(sizes, counts))
    if kind == "ascii":
        with open(path, "rb") as fh:
            fh.seek(offset)
            rows = _data_rows(fh.read())
        width = sum(counts)
        if len(rows) < declared:
            raise PointCloudFileError(
                f"read_points: {str(path)!r} is truncated: its header declares POINTS {declared}, but it "
                f"holds only {len(rows)} data rows"
            )
        short = next((i for i, row in enumerate(rows[:declared]) if len(row.split()) < width), None)
        if short is not None:
            raise PointCloudFileError(
                f"read_points: {str(path)!r} is truncated or corrupt: data row {short + 1} of {declared} has "
                f"{len(rows[short].split())} values, the header declares {width} per point"
            )
    elif kind == "binary":
        need, have = declared * point_bytes, size - offset
        if have < need:
            raise PointCloudFileError(
                f"read_points: {str(path)!r} is truncated: its header declares POINTS {declared} "
                f"({need} bytes of binary data), but it holds {have} bytes ({have // point_bytes} points)"
            )
    elif kind == "binary_compressed":
        with open(path, "rb") as fh:
            fh.seek(offset)
            sizes_raw = fh.read(8)
        if len(sizes_raw) < 8:
            raise PointCloudFileError(
                f"read_points: {str(path)!r} is truncated: its compressed data has no size fields"
            )
        packed, unpacked = struct.unpack("<II", sizes_raw)
        if unpacked != declared * point_bytes:
            raise PointCloudFileError(
                f"read_points: {str(path)!r} is corrupt: its header declares POINTS {declared} "
                f"({declared * point_bytes} bytes), its compressed data unpacks to {unpacked} bytes "
                f"({unpacked // point_bytes} points)"
            )
        if size - offset - 8 < packed:
            raise PointCloudFileError(
                f"read_points: {str(path)!r} is truncated: its compressed data should be {packed} bytes, "
                f"the file holds {size - offset - 8}"
            )
    else:
        raise PointCloudFileError(
            f"read_points: {str(path)!r} PCD header has DATA {kind!r}; expected ascii, binary or binary_compressed"
        )
    return declared

"""PLY and PCD readers in numpy: the x, y, z of a point cloud file, without Open3D.

- PLY: ``ascii``, ``binary_little_endian`` and ``binary_big_endian``; every scalar property type
  of the format (``char`` ... ``double`` and the ``int8`` ... ``float64`` aliases); list
  properties and other elements (faces, range grids) before or after the vertices are skipped.
- PCD (v0.5-0.7): ``DATA ascii``, ``binary`` and ``binary_compressed`` (LZF); ``TYPE`` F (4, 8
  bytes), I and U (1, 2, 4, 8 bytes), any ``COUNT`` for the fields other than x, y, z.

The readers return the vertices' ``x y z`` as an ``(N, 3)`` array of the file's type (float32
files stay exact when widened to float64); :func:`oaaformer.io.read_points` checks the values
(NaN/Inf refused). Anything else is refused with :class:`PointCloudFileError` naming the file and
what was found: an unknown property type or format, x/y/z missing or a list, a row with the wrong
number of values, non-numeric text, a file shorter than its header declares (both counts given,
see :mod:`.point_headers`), corrupt compressed data.
"""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

import numpy as np

from .point_headers import _HEAD_BYTES, _data_rows, _pcd_header, _pcd_ints, check_pcd, check_ply
from .points import PointCloudFileError

__all__ = ["read_ply", "read_pcd", "lzf_decompress"]

# PLY scalar types -> numpy type codes (without byte order)
PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
# PCD TYPE letter -> allowed SIZEs (numpy kind letters: F float, I signed, U unsigned)
PCD_TYPES = {"F": (4, 8), "I": (1, 2, 4, 8), "U": (1, 2, 4, 8)}

# a property: (name, type code) for scalars, (name, (count type, item type)) for lists
Prop = tuple[str, str | tuple[str, str]]
Element = tuple[str, int, list[Prop]]


def _fail(path: Path, message: str) -> PointCloudFileError:
    return PointCloudFileError(f"read_points: {str(path)!r} {message}")


# ---------------------------------------------------------------- PLY


def _ply_header(path: Path) -> tuple[str, list[Element], int]:
    """``(format, elements in file order, offset of the body)``; check_ply ran first (magic,
    end_header, vertex count, x/y/z names)."""
    with open(path, "rb") as fh:
        head = fh.read(_HEAD_BYTES)
    end = head.index(b"end_header")
    offset = end + len(b"end_header")
    offset += 2 if head[offset : offset + 2] == b"\r\n" else 1
    fmt, elements = None, []
    for lineno, raw in enumerate(head[:end].decode("ascii", errors="replace").splitlines()[1:], start=2):
        parts = raw.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        if parts[0] == "format" and len(parts) == 3:
            if parts[1] not in PLY_FORMATS:
                raise _fail(path, f"has PLY format {parts[1]!r}; expected one of {', '.join(PLY_FORMATS)}")
            fmt = parts[1]
        elif parts[0] == "element" and len(parts) == 3 and parts[2].isdigit():
            elements.append((parts[1], int(parts[2]), []))
        elif parts[0] == "property" and elements and (len(parts) == 3 or (len(parts) == 5 and parts[1] == "list")):
            types = parts[2:4] if parts[1] == "list" else parts[1:2]
            unknown = [t for t in types if t not in PLY_TYPES]
            if unknown:
                raise _fail(
                    path,
                    f"PLY property {parts[-1]!r} of element {elements[-1][0]!r} has type "
                    f"{unknown[0]!r}; expected one of {', '.join(PLY_TYPES)}",
                )
            kind = (PLY_TYPES[parts[2]], PLY_TYPES[parts[3]]) if parts[1] == "list" else PLY_TYPES[parts[1]]
            elements[-1][2].append((parts[-1], kind))
        else:
            raise _fail(path, f"has a malformed PLY header line {lineno}: {raw.strip()[:60]!r}")
    if fmt is None:
        raise _fail(path, "PLY header has no 'format <ascii|binary_little_endian|binary_big_endian> 1.0' line")
    return fmt, elements, offset


def _xyz_columns(path: Path, props: list[Prop]) -> list[int]:
    names = [name for name, _ in props]
    missing = [axis for axis in "xyz" if axis not in names]
    if missing:
        raise _fail(
            path,
            f"PLY vertices lack the propert{'y' if len(missing) == 1 else 'ies'} "
            f"{', '.join(missing)} (found {names[:8]})",
        )
    cols = []
    for axis in "xyz":
        i = names.index(axis)
        if not isinstance(props[i][1], str):
            raise _fail(path, f"PLY vertex property {axis!r} is a list; expected a number")
        cols.append(i)
    return cols


def read_ply(path: Path) -> np.ndarray:
    """``(N, 3)`` x, y, z of the ``vertex`` element of a PLY file (see the module docstring)."""
    path = Path(path)
    declared = check_ply(path)
    fmt, elements, offset = _ply_header(path)
    names = [e[0] for e in elements]
    index = names.index("vertex")
    before, (_, count, props) = elements[:index], elements[index]
    if count != declared:  # pragma: no cover - both come from the same line
        raise _fail(path, f"PLY header declares {declared} and {count} vertices")
    cols = _xyz_columns(path, props)
    if fmt == "ascii":
        return _ply_ascii(path, offset, before, count, props, cols)
    return _ply_binary(path, offset, PLY_FORMATS[fmt], before, count, props, cols)


def _ply_ascii(path, offset, before, count, props, cols) -> np.ndarray:
    with open(path, "rb") as fh:
        fh.seek(offset)
        rows = _data_rows(fh.read())
    start = sum(n for _, n, _ in before)  # one line per element instance
    rows = rows[start : start + count]
    if len(rows) < count:
        raise _fail(
            path, f"is truncated: its header declares {count} vertices, but the file holds only {len(rows)} vertex rows"
        )
    if all(isinstance(kind, str) for _, kind in props):
        return _parse_rows(path, rows, len(props), "vertex row", "vertex")[:, cols]
    picked = []  # list properties inside the vertices: walk each row
    for i, row in enumerate(rows):
        values, at, found = row.split(), 0, {}
        try:
            for p, (_, kind) in enumerate(props):
                if isinstance(kind, str):
                    found[p] = values[at]
                    at += 1
                else:
                    at += 1 + int(values[at])
        except (IndexError, ValueError):
            at = -1
        if at != len(values):
            raise _fail(
                path,
                f"is corrupt: vertex row {i + 1} of {count} does not match the header's "
                f"{len(props)} properties ({len(values)} values)",
            )
        picked.append(b" ".join(found[c] for c in cols))
    return _parse_rows(path, picked, 3, "vertex row", "vertex")


def _parse_rows(path: Path, rows: list[bytes], width: int, what: str, unit: str) -> np.ndarray:
    """``(len(rows), width) float64`` from text rows of exactly ``width`` numbers each."""
    import io

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an empty input's warning: refused below instead
            arr = np.loadtxt(io.BytesIO(b"\n".join(rows)), dtype=np.float64, comments=None, ndmin=2)
        if arr.shape == (len(rows), width):
            return arr
    except ValueError:
        pass
    for i, row in enumerate(rows):  # name the first bad row
        values = row.split()
        if len(values) != width:
            raise _fail(
                path,
                f"is corrupt: {what} {i + 1} of {len(rows)} has {len(values)} values, the header "
                f"declares {width} per {unit}",
            )
        if not _numeric(values):
            raise _fail(path, f"{what} {i + 1} is not numeric: {row[:60].decode(errors='replace')!r}")
    raise _fail(path, f"has {unit} rows that do not parse as {width} numbers each")  # pragma: no cover


def _numeric(values) -> bool:
    try:
        [float(v) for v in values]
    except ValueError:
        return False
    return True


def _ply_binary(path, offset, order, before, count, props, cols) -> np.ndarray:
    data = np.fromfile(path, dtype=np.uint8)
    pos = offset
    for name, n, element_props in before:
        pos = _skip_binary(path, data, pos, order, name, n, element_props)
    if all(isinstance(kind, str) for _, kind in props):
        dtype = np.dtype([(f"p{i}", order + kind) for i, (_, kind) in enumerate(props)])
        if len(data) - pos < count * dtype.itemsize:
            raise _fail(
                path,
                f"is truncated or corrupt: its header declares {count} vertices, but the file holds "
                f"only {max(len(data) - pos, 0) // dtype.itemsize} vertices' worth of bytes",
            )
        rows = np.frombuffer(data, dtype=dtype, count=count, offset=pos)
        return np.stack([rows[f"p{c}"].astype(np.float64) for c in cols], axis=1)
    # list properties inside the vertices: walk the rows
    out = np.empty((count, 3), np.float64)
    for i in range(count):
        values, pos = _binary_row(path, data, pos, order, "vertex", i, count, props)
        out[i] = [values[c] for c in cols]
    return out


def _binary_row(path, data, pos, order, name, i, count, props):
    values = {}
    try:
        for p, (_, kind) in enumerate(props):
            if isinstance(kind, str):
                size = int(kind[1])
                values[p] = float(np.frombuffer(data, order + kind, 1, pos)[0])
                pos += size
            else:
                n = int(np.frombuffer(data, order + kind[0], 1, pos)[0])
                if n < 0:
                    raise ValueError(n)
                pos += int(kind[0][1]) + n * int(kind[1][1])
                if pos > len(data):
                    raise ValueError(pos)
    except ValueError:
        raise _fail(
            path,
            f"is truncated or corrupt: {name} {i + 1} of {count} runs past the end of the file ({len(data)} bytes)",
        ) from None
    return values, pos


def _skip_binary(path, data, pos, order, name, count, props) -> int:
    if all(isinstance(kind, str) for _, kind in props):
        return pos + count * sum(int(kind[1]) for _, kind in props)
    for i in range(count):
        _, pos = _binary_row(path, data, pos, order, name, i, count, props)
    return pos


# ---------------------------------------------------------------- PCD


def read_pcd(path: Path) -> np.ndarray:
    """``(N, 3)`` x, y, z of a PCD file (see the module docstring)."""
    path = Path(path)
    declared = check_pcd(path)
    with open(path, "rb") as fh:
        head = fh.read(_HEAD_BYTES)
    fields, offset = _pcd_header(head)
    if declared is None:
        raise _fail(
            path, "is not a PCD file: no header ending in a DATA line (FIELDS ... DATA ascii|binary|binary_compressed)"
        )
    names = fields["FIELDS"]
    sizes = _pcd_ints(path, fields, "SIZE")
    counts = _pcd_ints(path, fields, "COUNT", ["1"] * len(names))
    types = [t.upper() for t in fields.get("TYPE", [])]
    if len(types) != len(names):
        raise _fail(path, f"PCD header lists {len(names)} FIELDS but {len(types)} TYPE values")
    for name, kind, size, n in zip(names, types, sizes, counts):
        if kind not in PCD_TYPES or size not in PCD_TYPES[kind]:
            raise _fail(path, f"PCD field {name!r} has TYPE {kind} SIZE {size}; expected F 4/8, I or U 1/2/4/8")
        if n < 1:
            raise _fail(path, f"PCD field {name!r} has COUNT {n}; expected >= 1")
    cols = [names.index(axis) for axis in "xyz"]
    for c in cols:
        if counts[c] != 1:
            raise _fail(path, f"PCD field {names[c]!r} has COUNT {counts[c]}; expected 1")
    codes = [f"<{kind.lower()}{size}" for kind, size in zip(types, sizes)]
    kind = fields["DATA"][0].lower()
    if kind == "ascii":
        with open(path, "rb") as fh:
            fh.seek(offset)
            rows = _data_rows(fh.read())[:declared]
        at = [sum(counts[:c]) for c in cols]
        return _parse_rows(path, rows, sum(counts), "data row", "point")[:, at]
    data = np.fromfile(path, dtype=np.uint8)
    if kind == "binary":  # one record per point (array of structs)
        dtype = np.dtype([(f"f{i}", code, (n,) if n > 1 else ()) for i, (code, n) in enumerate(zip(codes, counts))])
        rows = np.frombuffer(data, dtype=dtype, count=declared, offset=offset)
        return np.stack([rows[f"f{c}"].astype(np.float64) for c in cols], axis=1)
    # binary_compressed: uint32 compressed size, uint32 raw size, LZF data of one array per field
    packed, raw_size = struct.unpack("<II", data[offset : offset + 8].tobytes())
    try:
        raw = lzf_decompress(data[offset + 8 : offset + 8 + packed].tobytes(), raw_size)
    except ValueError as exc:
        raise _fail(path, f"has corrupt compressed data: {exc}") from None
    starts = np.cumsum([0] + [declared * size * n for size, n in zip(sizes, counts)])
    return np.stack([np.frombuffer(raw, codes[c], declared, int(starts[c])).astype(np.float64) for c in cols], axis=1)


def lzf_decompress(data: bytes, size: int) -> bytes:
    """Decompress an LZF stream (liblzf's format, used by PCD ``binary_compressed``) that must
    unpack to exactly ``size`` bytes.

    Raises:
        ValueError: a back reference before the start, a run past the end of the input, or an
            output of another size.
    """
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:  # a literal run of ctrl + 1 bytes
            run = ctrl + 1
            if i + run > n:
                raise ValueError(f"a literal run of {run} bytes at byte {i - 1} passes the end of the data ({n} bytes)")
            out += data[i : i + run]
            i += run
            continue
        length = ctrl >> 5  # a back reference: copy length + 2 bytes from distance back
        if length == 7:
            if i >= n:
                raise ValueError(f"the data ends inside a back reference at byte {i - 1}")
            length += data[i]
            i += 1
        if i >= n:
            raise ValueError(f"the data ends inside a back reference at byte {i - 1}")
        distance = ((ctrl & 0x1F) << 8) + data[i] + 1
        i += 1
        length += 2
        start = len(out) - distance
        if start < 0:
            raise ValueError(
                f"a back reference at byte {i - 2} points {distance} bytes back, before the start "
                f"(output so far {len(out)} bytes)"
            )
        if distance >= length:
            out += out[start : start + length]
        else:  # overlapping copy: the last `distance` bytes repeat
            pattern = bytes(out[start:])
            out += (pattern * (length // distance + 1))[:length]
        if len(out) > size:
            break
    if len(out) != size:
        raise ValueError(f"it unpacks to {len(out)}{'+' if len(out) > size else ''} bytes, the header declares {size}")
    return bytes(out)

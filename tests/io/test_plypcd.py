"""oaaformer.io.plypcd, the numpy PLY/PCD readers: hand-written files of every format, property
type and layout against the arrays they were written from, Open3D's reader on the same files
(where Open3D is installed), the real sample files against their documented ground truth, and bad
input (refused with the file named, never read as garbage)."""

from __future__ import annotations

import json
import struct
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from oaaformer.io import PointCloudFileError, read_points
from oaaformer.io.plypcd import PLY_TYPES, lzf_decompress

FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")


# ---------------------------------------------------------------- writers (independent of the reader)


def _table(rng, props, n):
    """A structured array with one random column per ``(ply type, name)``."""
    dtype = np.dtype([(name, PLY_TYPES[t]) for t, name in props])
    arr = np.zeros(n, dtype)
    for t, name in props:
        code = np.dtype(PLY_TYPES[t])
        if code.kind == "f":
            arr[name] = rng.normal(size=n) * 3
        else:
            info = np.iinfo(code)
            arr[name] = rng.integers(max(info.min, -1000), min(info.max, 1000), size=n, endpoint=True)
    return arr


def _ascii_rows(arr) -> bytes:
    return "".join(" ".join(repr(v.item()) for v in row) + "\n" for row in arr).encode()


def _binary(arr, order) -> bytes:
    return arr.astype(arr.dtype.newbyteorder(order)).tobytes()


def _ply(fmt, props, arr, *, before="", after="", body_before=b"", body_after=b"", eol="\n") -> bytes:
    header = ["ply", f"format {fmt} 1.0", "comment written by the tests", "obj_info is_mesh 0"]
    header += [before.rstrip("\n")] if before else []
    header += [f"element vertex {len(arr)}"] + [f"property {t} {name}" for t, name in props]
    header += [after.rstrip("\n")] if after else []
    header += ["end_header"]
    body = _ascii_rows(arr) if fmt == "ascii" else _binary(arr, "<" if "little" in fmt else ">")
    return eol.join(header).encode() + eol.encode() + body_before + body + body_after


def _xyz(arr) -> np.ndarray:
    return np.stack([arr[a].astype(np.float64) for a in "xyz"], axis=1)


def _lzf_compress(data: bytes, window: int = 512) -> bytes:
    """A plain greedy LZF compressor (liblzf's stream format), for the tests only."""
    out, lit, i = bytearray(), bytearray(), 0

    def flush():
        while lit:
            chunk = lit[:32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
            del lit[:32]

    while i < len(data):
        best, dist = 0, 0
        for d in range(1, min(i, window) + 1):
            n = 0
            while n < 264 and i + n < len(data) and data[i + n - d] == data[i + n]:
                n += 1
            if n > best:
                best, dist = n, d
        if best >= 3:
            flush()
            length, off = best - 2, dist - 1
            if length < 7:
                out.append((length << 5) | (off >> 8))
            else:
                out += bytes([(7 << 5) | (off >> 8), length - 7])
            out.append(off & 0xFF)
            i += best
        else:
            lit.append(data[i])
            i += 1
    flush()
    return bytes(out)


def _pcd(fields, types, sizes, counts, values, kind) -> bytes:
    """A PCD file of ``values`` (one ``(N, counts[k])`` array per field)."""
    n = len(values[0])
    header = (
        f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {' '.join(fields)}\n"
        f"SIZE {' '.join(map(str, sizes))}\nTYPE {' '.join(types)}\nCOUNT {' '.join(map(str, counts))}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {kind}\n"
    ).encode()
    codes = [f"<{t.lower()}{s}" for t, s in zip(types, sizes)]
    cols = [np.asarray(v, c).reshape(n, -1) for v, c in zip(values, codes)]
    if kind == "ascii":
        return header + "".join(" ".join(repr(x.item()) for c in cols for x in c[i]) + "\n" for i in range(n)).encode()
    if kind == "binary":
        return header + b"".join(b"".join(c[i].tobytes() for c in cols) for i in range(n))
    raw = b"".join(c.tobytes() for c in cols)  # one array per field
    packed = _lzf_compress(raw)
    return header + struct.pack("<II", len(packed), len(raw)) + packed


# ---------------------------------------------------------------- PLY

XYZ_TYPES = sorted(PLY_TYPES)


@pytest.mark.parametrize("xyz_type", XYZ_TYPES)
@pytest.mark.parametrize("fmt", FORMATS)
def test_ply_every_format_and_property_type(tmp_path, rng, fmt, xyz_type):
    # x, y, z out of order, between properties of other types
    props = [
        ("uchar", "red"),
        (xyz_type, "y"),
        ("float", "nx"),
        (xyz_type, "x"),
        ("ushort", "flags"),
        (xyz_type, "z"),
        ("double", "quality"),
    ]
    arr = _table(rng, props, 40)
    path = tmp_path / "c.ply"
    path.write_bytes(_ply(fmt, props, arr))
    got = read_points(path)
    assert got.dtype == np.float64 and got.shape == (40, 3)
    np.testing.assert_array_equal(got, _xyz(arr))


def _other_elements(fmt):
    """Elements before (a camera, faces) and after (a range grid, edges) the vertices, with their data."""
    before = (
        "element camera 1\nproperty float view_x\nproperty double view_y\n"
        "element face 2\nproperty list uchar int vertex_indices\nproperty uchar flag\n"
    )
    after = (
        "element range_grid 3\nproperty list uchar int vertex_indices\n"
        "element edge 2\nproperty int v1\nproperty int v2\n"
    )
    if fmt == "ascii":
        return before, after, b"0.5 1.5\n3 0 1 2 7\n4 0 1 2 3 9\n", b"1 4\n0\n2 1 2\n0 1\n1 2\n"
    o = "<" if "little" in fmt else ">"
    body_before = (
        struct.pack(o + "fd", 0.5, 1.5)
        + struct.pack(o + "B3iB", 3, 0, 1, 2, 7)
        + struct.pack(o + "B4iB", 4, 0, 1, 2, 3, 9)
    )
    body_after = (
        struct.pack(o + "Bi", 1, 4)
        + struct.pack(o + "B", 0)
        + struct.pack(o + "B2i", 2, 1, 2)
        + struct.pack(o + "4i", 0, 1, 1, 2)
    )
    return before, after, body_before, body_after


@pytest.mark.parametrize("fmt", FORMATS)
def test_ply_elements_before_and_after_the_vertices(tmp_path, rng, fmt):
    props = [("float", "x"), ("float", "y"), ("float", "z"), ("uchar", "alpha")]
    arr = _table(rng, props, 6)
    before, after, body_before, body_after = _other_elements(fmt)
    path = tmp_path / "mesh.ply"
    path.write_bytes(_ply(fmt, props, arr, before=before, after=after, body_before=body_before, body_after=body_after))
    np.testing.assert_array_equal(read_points(path), _xyz(arr))
    # the same file cut inside the vertices: refused with the counts
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - len(body_after) - 20])
    with pytest.raises(
        PointCloudFileError,
        match=r"mesh.ply' is (truncated.*declares 6 vertices.*only [0-5] vert|"
        r"corrupt: vertex row 6 of 6 has [0-3] values)",
    ):
        read_points(path)


@pytest.mark.parametrize("fmt", FORMATS)
def test_ply_list_property_inside_the_vertices(tmp_path, fmt):
    xyz = np.arange(12, dtype=np.float64).reshape(4, 3) / 4 - 1
    lists = [[], [1.5], [2.5, 3.5, 4.5], [0.25, 0.5]]
    header = (
        "ply\nformat {} 1.0\nelement vertex 4\nproperty float x\nproperty list uchar float extra\n"
        "property double y\nproperty short z\nend_header\n"
    )
    z = np.array([1, -2, 3, 4], np.int16)
    if fmt == "ascii":
        body = "".join(
            f"{x!r} {len(li)} {' '.join(map(repr, li))} {y!r} {zz}\n".replace("  ", " ")
            for (x, y, _), li, zz in zip(xyz.tolist(), lists, z.tolist())
        ).encode()
    else:
        o = "<" if "little" in fmt else ">"
        body = b"".join(
            struct.pack(o + f"fB{len(li)}fdh", x, len(li), *li, y, zz) for (x, y, _), li, zz in zip(xyz, lists, z)
        )
    path = tmp_path / "v.ply"
    path.write_bytes(header.format(fmt).encode() + body)
    np.testing.assert_array_equal(read_points(path), np.stack([xyz[:, 0], xyz[:, 1], z], axis=1))
    path.write_bytes(header.format(fmt).encode() + body[:-3])
    with pytest.raises(PointCloudFileError, match=r"v.ply' is (truncated or )?corrupt: vertex (row )?4 of 4"):
        read_points(path)


def test_ply_crlf_header_and_body(tmp_path, rng):
    props = [("float", "x"), ("float", "y"), ("float", "z")]
    arr = _table(rng, props, 5)
    path = tmp_path / "crlf.ply"
    path.write_bytes(_ply("binary_little_endian", props, arr, eol="\r\n"))
    np.testing.assert_array_equal(read_points(path), _xyz(arr))
    path.write_bytes(_ply("ascii", props, arr, eol="\r\n").replace(b"\n", b"\r\n").replace(b"\r\r", b"\r"))
    np.testing.assert_array_equal(read_points(path), _xyz(arr))


XYZ = "element vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
BODY = b"1 2 3\n4 5 6\n7 8 9\n"


@pytest.mark.parametrize(
    "header, body, match",
    [
        (
            "format ascii 1.0\nelement vertex 3\nproperty int64 x\nproperty float y\nproperty float z\n",
            BODY,
            r"PLY property 'x' of element 'vertex' has type 'int64'; expected one of char, int8",
        ),
        (
            "format ascii 1.0\n" + XYZ + "element face 1\nproperty list uint8 quad vertex_indices\n",
            BODY + b"1 0\n",
            r"PLY property 'vertex_indices' of element 'face' has type 'quad'",
        ),
        (
            "format utf8 1.0\n" + XYZ,
            BODY,
            r"has PLY format 'utf8'; expected one of ascii, binary_little_endian, binary_big_endian",
        ),
        (XYZ, BODY, r"PLY header has no 'format <ascii\|binary_little_endian\|binary_big_endian> 1.0' line"),
        (
            "format ascii 1.0\nelement vertex 3\nproperty list uchar float x\nproperty float y\nproperty float z\n",
            b"1 1 2 3\n1 4 5 6\n1 7 8 9\n",
            r"PLY vertex property 'x' is a list; expected a number",
        ),
        # x, y, z named, but in another element than the vertices
        (
            "format ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float w\n"
            "element normal 1\nproperty float z\n",
            BODY + b"1\n",
            r"PLY vertices lack the property z \(found \['x', 'y', 'w'\]\)",
        ),
        ("format ascii 1.0\n" + XYZ + "propertyx float w\n", BODY, r"malformed PLY header line 7: 'propertyx float w'"),
        (
            "format ascii 1.0\n" + XYZ,
            b"1 2 3\n4 5 6 6.5\n7 8 9\n",
            r"is corrupt: vertex row 2 of 3 has 4 values, the header declares 3 per vertex",
        ),
        # a short row that still leaves as many rows as declared (a face follows): found by its width
        (
            "format ascii 1.0\n" + XYZ + "element face 1\nproperty list uchar int vertex_indices\n",
            b"1 2 3\n4 5\n7 8 9\n3 0 1 2\n",
            r"vertex row 2 of 3 has 2 values, the header declares 3",
        ),
        ("format ascii 1.0\n" + XYZ, b"1 2 3\n4 five 6\n7 8 9\n", r"vertex row 2 is not numeric: b?'4 five 6'"),
        (
            "format ascii 1.0\n" + XYZ,
            b"1 2 3\nnan 5 6\n7 8 inf\n",
            r"has 2 point\(s\) with NaN/Inf coordinates \(first at row 1\); remove them first",
        ),
        (
            "format binary_little_endian 1.0\n" + XYZ,
            np.array([[1, 2, 3], [4, np.nan, 6], [7, 8, 9]], "<f4").tobytes(),
            r"has 1 point\(s\) with NaN/Inf coordinates \(first at row 1\)",
        ),
        # binary data after a list element: its length is only known by walking it
        (
            "format binary_little_endian 1.0\nelement face 1\nproperty list uchar int vertex_indices\n" + XYZ,
            struct.pack("<B3i", 3, 0, 1, 2) + np.zeros((2, 3), "<f4").tobytes(),
            r"is truncated or corrupt: its header declares 3 vertices, "
            r"but the file holds only 2 vertices' worth of bytes",
        ),
        (
            "format binary_little_endian 1.0\nelement face 2\nproperty list uchar int vertex_indices\n" + XYZ,
            struct.pack("<B3i", 3, 0, 1, 2) + struct.pack("<B", 200),
            r"is truncated or corrupt: face 2 of 2 runs past the end of the file \(18\d bytes\)",
        ),
    ],
)
def test_ply_bad_input_is_refused_with_the_reason(tmp_path, header, body, match):
    path = tmp_path / "c.ply"
    path.write_bytes(b"ply\n" + header.encode() + b"end_header\n" + body)
    with pytest.raises(PointCloudFileError, match=r"read_points: '.*c.ply'.*" + match):
        read_points(path)


# ---------------------------------------------------------------- PCD

LAYOUTS = {
    "xyz": (["x", "y", "z"], ["F"] * 3, [4] * 3, [1] * 3),
    "pcl-normals": (
        ["x", "y", "z", "rgb", "normal_x", "normal_y", "normal_z", "curvature"],
        ["F"] * 8,
        [4] * 8,
        [1] * 8,
    ),
    # padding fields and arrays (COUNT > 1), integer types, double x, y, z in another order
    "mixed": (
        ["intensity", "z", "_", "x", "hist", "y", "_", "label"],
        ["I", "F", "U", "F", "F", "F", "U", "U"],
        [2, 8, 1, 8, 4, 8, 1, 4],
        [1, 1, 3, 1, 5, 1, 2, 1],
    ),
    "integers": (["x", "y", "z", "ring"], ["I", "I", "U", "U"], [4, 2, 1, 2], [1, 1, 1, 1]),
}


def _values(rng, types, sizes, counts, n):
    out = []
    for t, s, c in zip(types, sizes, counts):
        if t == "F":
            out.append(rng.normal(size=(n, c)).astype(f"<f{s}"))
        else:
            info = np.iinfo(f"<{t.lower()}{s}")
            out.append(rng.integers(max(info.min, -500), min(info.max, 500), size=(n, c), endpoint=True))
    return out


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("kind", ["ascii", "binary", "binary_compressed"])
def test_pcd_every_data_kind_and_layout(tmp_path, rng, kind, layout):
    fields, types, sizes, counts = LAYOUTS[layout]
    values = _values(rng, types, sizes, counts, 25)
    path = tmp_path / "c.pcd"
    path.write_bytes(_pcd(fields, types, sizes, counts, values, kind))
    got = read_points(path)
    want = np.concatenate([values[fields.index(a)].astype(np.float64) for a in "xyz"], axis=1)
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, want)


def _pcd_header(fields="x y z", size="4 4 4", type_="F F F", count="1 1 1", n=2, kind="ascii") -> str:
    lines = [
        f"FIELDS {fields}",
        f"SIZE {size}",
        f"TYPE {type_}" if type_ is not None else "",
        f"COUNT {count}",
        f"WIDTH {n}",
        "HEIGHT 1",
        f"POINTS {n}",
        f"DATA {kind}",
    ]
    return "VERSION 0.7\n" + "".join(line + "\n" for line in lines if line)


@pytest.mark.parametrize(
    "text, match",
    [
        (_pcd_header(type_=None) + "1 2 3\n4 5 6\n", r"PCD header lists 3 FIELDS but 0 TYPE values"),
        (
            _pcd_header(type_="F F Q") + "1 2 3\n4 5 6\n",
            r"PCD field 'z' has TYPE Q SIZE 4; expected F 4/8, I or U 1/2/4/8",
        ),
        (_pcd_header(size="4 4 2") + "1 2 3\n4 5 6\n", r"PCD field 'z' has TYPE F SIZE 2"),
        (_pcd_header(count="1 2 1") + "1 2 3 4\n4 5 6 7\n", r"PCD field 'y' has COUNT 2; expected 1"),
        (_pcd_header(count="1 1 0") + "1 2\n4 5\n", r"PCD field 'z' has COUNT 0; expected >= 1"),
        (_pcd_header() + "1 2 3\n4 5 6 7\n", r"is corrupt: data row 2 of 2 has 4 values, the header declares 3"),
        (_pcd_header() + "1 2 3\n4 x 6\n", r"data row 2 is not numeric: b?'4 x 6'"),
        (_pcd_header() + "1 2 3\nnan nan nan\n", r"has 1 point\(s\) with NaN/Inf coordinates \(first at row 1\)"),
        ("just some text\nwithout a header\n", r"is not a PCD file: no header ending in a DATA line"),
    ],
)
def test_pcd_bad_input_is_refused_with_the_reason(tmp_path, text, match):
    path = tmp_path / "c.pcd"
    path.write_bytes(text.encode())
    with pytest.raises(PointCloudFileError, match=r"read_points: '.*c.pcd'.*" + match):
        read_points(path)


def test_pcd_truncated_compressed_data(tmp_path, rng):
    fields, types, sizes, counts = LAYOUTS["pcl-normals"]
    path = tmp_path / "c.pcd"
    path.write_bytes(_pcd(fields, types, sizes, counts, _values(rng, types, sizes, counts, 30), "binary_compressed"))
    data = path.read_bytes()
    path.write_bytes(data[:-100])
    with pytest.raises(
        PointCloudFileError,
        match=r"c.pcd' is truncated: its compressed data should be \d+ bytes, "
        r"the file holds \d+",
    ):
        read_points(path)


def test_pcd_corrupt_compressed_data(tmp_path):
    head = _pcd_header(n=2, kind="binary_compressed").encode()
    path = tmp_path / "c.pcd"
    # declares 24 raw bytes; the stream's first op copies from before the start
    path.write_bytes(head + struct.pack("<II", 2, 24) + b"\x80\x05")
    with pytest.raises(
        PointCloudFileError,
        match=r"c.pcd' has corrupt compressed data: a back reference at byte 0 "
        r"points 6 bytes back, before the start",
    ):
        read_points(path)
    path.write_bytes(head + struct.pack("<II", 5, 24) + b"\x03abcd")  # unpacks to 4 of 24 bytes
    with pytest.raises(
        PointCloudFileError,
        match=r"has corrupt compressed data: it unpacks to 4 bytes, the header "
        r"declares 24",
    ):
        read_points(path)


# ---------------------------------------------------------------- LZF


@pytest.mark.parametrize(
    "stream, raw",
    [
        (b"\x02abc", b"abc"),  # a literal run
        (b"\x02abc\x80\x02", b"abcabcabc"),  # a back reference overlapping its own output
        (b"\x00a\xe0\x0a\x00", b"a" * 20),  # a long back reference (length byte)
        (b"\x03wxyz\x20\x01\x01!?", b"wxyzyzy!?"),  # a short one, then literals again
        (b"", b""),
    ],
)
def test_lzf_known_streams(stream, raw):
    assert lzf_decompress(stream, len(raw)) == raw


@pytest.mark.parametrize(
    "stream, size, match",
    [
        (b"\x05ab", 6, r"a literal run of 6 bytes at byte 0 passes the end of the data \(3 bytes\)"),
        (b"\x00a\x40\x03", 4, r"a back reference at byte 2 points 4 bytes back, before the start \(output so far 1"),
        (b"\x00a\xe0", 9, r"the data ends inside a back reference at byte 2"),
        (b"\x00a\x20", 9, r"the data ends inside a back reference at byte 2"),
        (b"\x02abc", 2, r"it unpacks to 3\+ bytes, the header declares 2"),
    ],
)
def test_lzf_corrupt_streams(stream, size, match):
    with pytest.raises(ValueError, match=match):
        lzf_decompress(stream, size)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.sampled_from([b"a", b"b", b"abc", b"\x00\x00\x00\x00", b"xyz" * 30, b"\xff"]) | st.binary(max_size=40),
        max_size=30,
    ).map(b"".join)
)
def test_lzf_roundtrip(raw):
    assert lzf_decompress(_lzf_compress(raw), len(raw)) == raw


# ---------------------------------------------------------------- against Open3D


def _o3d():
    import open3d as o3d

    return o3d


@pytest.mark.open3d
@pytest.mark.parametrize(
    "ext, ascii_, compressed",
    [
        (".ply", False, False),
        (".ply", True, False),
        (".pcd", False, False),
        (".pcd", True, False),
        (".pcd", False, True),
    ],
)
def test_files_open3d_writes(tmp_path, rng, ext, ascii_, compressed):
    o3d = _o3d()
    pts = rng.normal(size=(700, 3)) * 4
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.colors = o3d.utility.Vector3dVector(rng.uniform(size=(700, 3)))
    pcd.normals = o3d.utility.Vector3dVector(rng.normal(size=(700, 3)))
    path = tmp_path / f"o{ext}"
    assert o3d.io.write_point_cloud(str(path), pcd, write_ascii=ascii_, compressed=compressed)
    got = read_points(path)
    np.testing.assert_array_equal(got, np.asarray(o3d.io.read_point_cloud(str(path)).points))
    # Open3D writes PLY x, y, z as double, PCD as float, ASCII with a few decimals
    np.testing.assert_allclose(got, pts, rtol=0, atol=1e-4 if ascii_ else 1e-5 if ext == ".pcd" else 0)


@pytest.mark.open3d
@pytest.mark.parametrize("xyz_type", ["float", "double", "int", "uchar", "short"])
@pytest.mark.parametrize("fmt", FORMATS)
def test_hand_written_ply_reads_as_open3d_reads_it(tmp_path, rng, fmt, xyz_type):
    props = [("uchar", "red"), (xyz_type, "x"), (xyz_type, "y"), ("float", "nx"), (xyz_type, "z")]
    arr = _table(rng, props, 30)
    before, after, body_before, body_after = _other_elements(fmt)
    path = tmp_path / "h.ply"
    path.write_bytes(_ply(fmt, props, arr, before=before, after=after, body_before=body_before, body_after=body_after))
    np.testing.assert_array_equal(read_points(path), np.asarray(_o3d().io.read_point_cloud(str(path)).points))


@pytest.mark.open3d
@pytest.mark.parametrize("layout", ["xyz", "pcl-normals", "integers"])
@pytest.mark.parametrize("kind", ["ascii", "binary", "binary_compressed"])
def test_hand_written_pcd_reads_as_open3d_reads_it(tmp_path, rng, kind, layout):
    fields, types, sizes, counts = LAYOUTS[layout]
    path = tmp_path / "h.pcd"
    path.write_bytes(_pcd(fields, types, sizes, counts, _values(rng, types, sizes, counts, 25), kind))
    np.testing.assert_array_equal(read_points(path), np.asarray(_o3d().io.read_point_cloud(str(path)).points))


# ---------------------------------------------------------------- the real sample files


def _within(src, ref, T, radius):
    from scipy.spatial import cKDTree

    moved = src @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
    return float((cKDTree(ref).query(moved, distance_upper_bound=radius)[0] < radius).mean())


def test_real_files_without_open3d(shared_data, monkeypatch):
    """Counts from the data's README/gt.json, and the documented alignment of each pair under its
    ground truth (only right if every coordinate was read right), with Open3D made unimportable."""
    monkeypatch.setitem(sys.modules, "open3d", None)
    bunny = shared_data / "stanford_bunny"
    gt = json.loads((bunny / "pairs/bun045_to_bun000/gt.json").read_text())
    src = read_points(bunny / "pairs/bun045_to_bun000/bun045.ply")
    ref = read_points(bunny / "pairs/bun045_to_bun000/bun000.ply")
    assert (len(src), len(ref)) == (gt["source"]["num_points"], gt["target"]["num_points"]) == (40097, 40256)
    assert _within(src, ref, gt["T_source_to_target"], 0.001) == pytest.approx(0.914, abs=0.005)  # README: 91.4 %
    assert _within(src, ref, np.eye(4), 0.001) < 0.06  # README: 4.5 %
    assert read_points(bunny / "bun_zipper_res3.ply").shape == (1889, 3)  # a mesh: its 1889 vertices
    pairs = shared_data / "3dmatch/pairs"
    gt = json.loads((pairs / "teaser_fullres_redkitchen_0_4/gt.json").read_text())
    src = read_points(pairs / "teaser_fullres_redkitchen_0_4/cloud_bin_4.ply")
    ref = read_points(pairs / "teaser_fullres_redkitchen_0_4/cloud_bin_0.ply")
    assert (len(src), len(ref)) == (313395, 258342)
    assert _within(src, ref, gt["T_source_to_target"], 0.05) == pytest.approx(0.553, abs=0.005)  # README table
    assert _within(src, ref, np.eye(4), 0.05) == pytest.approx(0.102, abs=0.005)
    gt = json.loads((pairs / "mac_fullres_redkitchen_0_7/gt.json").read_text())
    pcd = read_points(pairs / "mac_fullres_redkitchen_0_7/cloud_bin_7.pcd")  # binary PCD
    assert len(pcd) == gt["source"]["num_points"] == 246311
    aligned, identity = _within(pcd, ref, gt["T_source_to_target"], 0.05), _within(pcd, ref, np.eye(4), 0.05)
    assert aligned > gt["overlap"]["gt_overlap_log"] and aligned > identity + 0.1  # 0.34 against 0.19
    # RegTR's voxelised fragment 0 is an exact subset of the full-resolution PLY (README)
    sub = read_points(pairs / "regtr_redkitchen_0_5/cloud_bin_0.pth")
    rows = lambda a: {r.tobytes() for r in np.ascontiguousarray(a, np.float32)}  # noqa: E731
    assert rows(sub) <= rows(ref)

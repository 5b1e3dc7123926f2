"""PLY and PCD files whose header declares more points than the file holds are refused with both
counts (Open3D alone returns the declared count, padded with uninitialised memory); complete
files, Open3D's own output and the real sample files still read (as Open3D reads them)."""

from __future__ import annotations

import glob

import numpy as np
import pytest

from oaaformer.io import PointCloudFileError, read_points


def _o3d_write(path, pts, **kw):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    assert o3d.io.write_point_cloud(str(path), pcd, **kw)
    return path


def _pcd(n, kind, body: bytes, fields="x y z", sizes="4 4 4", types="F F F", counts="1 1 1") -> bytes:
    return (
        f"# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {sizes}\nTYPE {types}\nCOUNT {counts}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {kind}\n"
    ).encode() + body


PTS = np.arange(30, dtype="<f4").reshape(10, 3)


def _rows(k):
    return "".join(f"{i} {i + 1} {i + 2}\n" for i in range(k)).encode()


def test_truncated_ascii_pcd_gives_both_counts(tmp_path):
    path = tmp_path / "cut.pcd"
    path.write_bytes(_pcd(10, "ascii", _rows(4)))
    with pytest.raises(
        PointCloudFileError,
        match=r"cut.pcd' is truncated: its header declares POINTS 10, but it "
        r"holds only 4 data rows",
    ):
        read_points(path)
    path.write_bytes(_pcd(10, "ascii", _rows(9) + b"9 10"))  # cut inside the last row
    with pytest.raises(PointCloudFileError, match="data row 10 of 10 has 2 values, the header declares 3"):
        read_points(path)
    path.write_bytes(_pcd(10, "ascii", _rows(10)))
    np.testing.assert_array_equal(read_points(path), np.arange(10)[:, None] + np.arange(3)[None, :])


def test_truncated_binary_pcd_gives_both_counts(tmp_path):
    path = tmp_path / "cut.pcd"
    path.write_bytes(_pcd(10, "binary", PTS[:6].tobytes()))
    with pytest.raises(
        PointCloudFileError,
        match=r"declares POINTS 10 \(120 bytes of binary data\), but it holds "
        r"72 bytes \(6 points\)",
    ):
        read_points(path)
    path.write_bytes(_pcd(10, "binary", PTS.tobytes()))
    np.testing.assert_array_equal(read_points(path), PTS.astype(np.float64))


@pytest.mark.open3d
def test_truncated_compressed_pcd(tmp_path, rng):
    cloud = rng.normal(size=(500, 3))
    good = _o3d_write(tmp_path / "c.pcd", cloud, compressed=True)
    np.testing.assert_allclose(read_points(good), cloud.astype(np.float32), rtol=0, atol=0)
    (tmp_path / "cut.pcd").write_bytes(good.read_bytes()[:-200])
    with pytest.raises(
        PointCloudFileError,
        match=r"cut.pcd' is truncated: its compressed data should be \d+ bytes, "
        r"the file holds \d+",
    ):
        read_points(tmp_path / "cut.pcd")


@pytest.mark.open3d
@pytest.mark.parametrize("ascii_", [False, True])
def test_open3d_pcd_files_pass_the_check(tmp_path, rng, ascii_):
    cloud = rng.normal(size=(300, 3))
    path = _o3d_write(tmp_path / "a.pcd", cloud, write_ascii=ascii_)
    assert read_points(path).shape == (300, 3)
    (tmp_path / "cut.pcd").write_bytes(path.read_bytes()[:-100])
    with pytest.raises(PointCloudFileError, match=r"cut.pcd' is truncated.*declares POINTS 300"):
        read_points(tmp_path / "cut.pcd")


def test_pcd_header_problems_are_named(tmp_path):
    path = tmp_path / "h.pcd"
    path.write_bytes(_pcd(3, "binary", PTS[:3].tobytes(), fields="a b c"))
    with pytest.raises(PointCloudFileError, match=r"PCD fields lack x, y, z \(found \['a', 'b', 'c'\]\)"):
        read_points(path)
    path.write_bytes(_pcd(0, "binary", b""))
    with pytest.raises(PointCloudFileError, match=r"holds no points \(POINTS 0\)"):
        read_points(path)
    path.write_bytes(_pcd(3, "binary", PTS[:3].tobytes(), sizes="4 4"))
    with pytest.raises(PointCloudFileError, match="lists 3 FIELDS but 2 SIZE"):
        read_points(path)
    path.write_bytes(_pcd(3, "lzf", PTS[:3].tobytes()))
    with pytest.raises(PointCloudFileError, match="DATA 'lzf'; expected ascii, binary or binary_compressed"):
        read_points(path)


def _ply(n, fmt, body: bytes, extra_elements="") -> bytes:
    return (
        f"ply\nformat {fmt} 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
        f"{extra_elements}end_header\n"
    ).encode() + body


def test_truncated_ply_gives_both_counts(tmp_path):
    path = tmp_path / "cut.ply"
    path.write_bytes(_ply(10, "binary_little_endian", PTS[:6].tobytes()))
    with pytest.raises(PointCloudFileError, match=r"declares 10 vertices, but the file holds only 6 vertices"):
        read_points(path)
    path.write_bytes(_ply(10, "ascii", _rows(6)))
    with pytest.raises(PointCloudFileError, match=r"declares 10 vertices, but the file holds only 6 rows"):
        read_points(path)
    path.write_bytes(_ply(10, "binary_little_endian", PTS.tobytes()))
    np.testing.assert_array_equal(read_points(path), PTS.astype(np.float64))


def test_ply_with_a_face_list_after_the_vertices(tmp_path):
    faces = "element face 1\nproperty list uchar int vertex_indices\n"
    path = tmp_path / "mesh.ply"
    path.write_bytes(_ply(3, "ascii", _rows(3) + b"3 0 1 2\n", faces))
    assert read_points(path).shape == (3, 3)
    path.write_bytes(_ply(5, "ascii", _rows(3) + b"3 0 1 2\n", faces))  # 4 rows for 5 vertices + 1 face
    with pytest.raises(PointCloudFileError, match="declares 5 vertices, but the file holds only 4 rows"):
        read_points(path)


@pytest.mark.open3d
def test_real_ply_and_pcd_files_read(shared_data):
    files = sorted(glob.glob(str(shared_data / "**" / "*.p[cl][dy]"), recursive=True))
    assert len(files) >= 5
    import open3d as o3d

    for path in files:
        pts = read_points(path)
        np.testing.assert_array_equal(pts, np.asarray(o3d.io.read_point_cloud(path).points))

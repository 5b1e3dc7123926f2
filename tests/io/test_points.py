"""oaaformer.io.points: every reader against the array it was written from, real files, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from oaaformer.io import PointCloudError, PointCloudFileError, read_points, write_points


@pytest.fixture
def cloud(rng) -> np.ndarray:
    return rng.normal(size=(257, 3)) * np.array([1.0, 2.0, 0.5])


def _o3d_write(path, pts, **kw):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    assert o3d.io.write_point_cloud(str(path), pcd, **kw)


@pytest.mark.open3d
@pytest.mark.parametrize("ascii_", [False, True])
@pytest.mark.parametrize("ext", [".ply", ".pcd"])
def test_open3d_formats_roundtrip(tmp_path, cloud, ext, ascii_):
    path = tmp_path / f"c{ext}"
    _o3d_write(path, cloud, write_ascii=ascii_)
    got = read_points(path)
    assert got.shape == (257, 3) and got.dtype == np.float64
    np.testing.assert_allclose(got, cloud, rtol=0, atol=1e-5)


def test_text_formats(tmp_path, cloud):
    # 6 columns (xyz + normals): the reader keeps xyz
    six = np.hstack([cloud, np.ones((len(cloud), 3))])
    np.savetxt(tmp_path / "a.xyz", six, fmt="%.9f")
    np.savetxt(tmp_path / "b.txt", cloud, fmt="%.9f", header="x y z", comments="")
    np.savetxt(tmp_path / "c.csv", cloud, fmt="%.9f", delimiter=",")
    for name in ("a.xyz", "b.txt", "c.csv"):
        np.testing.assert_allclose(read_points(tmp_path / name), cloud, atol=1e-8, err_msg=name)


def test_numpy_and_torch_formats(tmp_path, cloud):
    np.save(tmp_path / "a.npy", cloud.astype(np.float32))
    np.savez(tmp_path / "b.npz", points=cloud, other=np.zeros(3))
    np.savez(tmp_path / "c.npz", cloud)  # single unnamed array
    torch.save(cloud, tmp_path / "d.pth")  # numpy array, as the 3DMatch fragments
    torch.save(torch.from_numpy(np.hstack([cloud, cloud[:, :1]])), tmp_path / "e.pth")  # tensor (N,4)
    torch.save({"points": torch.from_numpy(cloud)}, tmp_path / "f.pt")
    np.testing.assert_allclose(read_points(tmp_path / "a.npy"), cloud, atol=1e-6)
    for name in ("b.npz", "c.npz", "d.pth", "e.pth", "f.pt"):
        np.testing.assert_array_equal(read_points(tmp_path / name), cloud, err_msg=name)


def test_kitti_bin(tmp_path, cloud):
    scan = np.hstack([cloud, np.linspace(0, 1, len(cloud))[:, None]]).astype("<f4")
    scan.tofile(tmp_path / "000000.bin")
    got = read_points(tmp_path / "000000.bin")
    np.testing.assert_array_equal(got, scan[:, :3].astype(np.float64))


@pytest.mark.parametrize("ext", [".ply", ".npy"])
def test_write_points_roundtrip_and_no_overwrite(tmp_path, cloud, ext):
    path = tmp_path / f"out{ext}"
    write_points(path, torch.from_numpy(cloud))
    tol = 1e-6 * np.abs(cloud).max() if ext == ".ply" else 0  # ply stores float32
    np.testing.assert_allclose(read_points(path), cloud, rtol=0, atol=tol + 1e-7)
    with pytest.raises(FileExistsError, match="exists"):
        write_points(path, cloud[:10])
    write_points(path, cloud[:10], overwrite=True)
    assert read_points(path).shape == (10, 3)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temp file left


def test_write_points_rejects(tmp_path, cloud):
    with pytest.raises(PointCloudFileError, match="unsupported output extension '.xyz'"):
        write_points(tmp_path / "a.xyz", cloud)
    with pytest.raises(PointCloudError, match="NaN"):
        write_points(tmp_path / "a.ply", np.full((3, 3), np.nan))
    assert not list(tmp_path.iterdir())


# --- bad input: one clear error each ---------------------------------------------------------


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_points(tmp_path / "nope.ply")


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".xyz", ".npy", ".pth", ".bin"])
def test_empty_file(tmp_path, ext):
    (tmp_path / f"e{ext}").write_bytes(b"")
    with pytest.raises(PointCloudFileError, match="empty"):
        read_points(tmp_path / f"e{ext}")


def test_unsupported_extension_and_directory(tmp_path):
    (tmp_path / "a.obj").write_text("v 0 0 0\n")
    with pytest.raises(PointCloudFileError, match=r"unsupported file extension '\.obj'"):
        read_points(tmp_path / "a.obj")
    with pytest.raises(PointCloudFileError, match="directory"):
        read_points(tmp_path)


def test_wrong_column_count(tmp_path):
    np.savetxt(tmp_path / "two.xyz", np.ones((5, 2)))
    np.save(tmp_path / "two.npy", np.ones((5, 2)))
    np.save(tmp_path / "flat.npy", np.ones(9))
    torch.save(np.ones((5, 2)), tmp_path / "two.pth")
    for name in ("two.xyz", "two.npy", "two.pth"):
        with pytest.raises(PointCloudFileError, match="2 column"):
            read_points(tmp_path / name)
    with pytest.raises(PointCloudFileError, match=r"shape \(9,\)"):
        read_points(tmp_path / "flat.npy")
    (tmp_path / "ragged.xyz").write_text("1 2 3\n4 5\n")
    with pytest.raises(PointCloudFileError, match="line 2 has 2 column"):
        read_points(tmp_path / "ragged.xyz")
    (tmp_path / "odd.bin").write_bytes(b"\0" * 20)
    with pytest.raises(PointCloudFileError, match="multiple of 16"):
        read_points(tmp_path / "odd.bin")


def test_nan_inf_rejected(tmp_path, cloud):
    bad = cloud.copy()
    bad[5, 1] = np.nan
    bad[9, 0] = np.inf
    np.save(tmp_path / "nan.npy", bad)
    np.savetxt(tmp_path / "nan.xyz", bad)
    for name in ("nan.npy", "nan.xyz"):
        with pytest.raises(PointCloudFileError, match=r"2 point\(s\) with NaN/Inf.*row 5"):
            read_points(tmp_path / name)


def test_corrupt_files(tmp_path):
    (tmp_path / "junk.pth").write_bytes(b"not a torch file at all")
    (tmp_path / "junk.npy").write_bytes(b"garbage!")
    (tmp_path / "junk.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nend_header\n")
    (tmp_path / "magic.ply").write_bytes(b"garbage")
    (tmp_path / "trunc.ply").write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\n"
        b"end_header\n1 2 3\n"
    )
    (tmp_path / "junk.pcd").write_bytes(b"garbage pcd")
    (tmp_path / "words.xyz").write_text("1 2 3\nfoo bar baz\n")
    with pytest.raises(PointCloudFileError, match="not a readable torch file"):
        read_points(tmp_path / "junk.pth")
    with pytest.raises(PointCloudFileError, match="not a readable .npy"):
        read_points(tmp_path / "junk.npy")
    with pytest.raises(PointCloudFileError, match=r"no points \(element vertex 0\)"):
        read_points(tmp_path / "junk.ply")
    with pytest.raises(PointCloudFileError, match="not a PLY file"):
        read_points(tmp_path / "magic.ply")
    with pytest.raises(PointCloudFileError, match="truncated or corrupt: its header declares 5 vertices"):
        read_points(tmp_path / "trunc.ply")  # header says 5 vertices, body holds 1
    good = write_points(tmp_path / "good.ply", np.random.default_rng(0).normal(size=(100, 3)))
    (tmp_path / "cut.ply").write_bytes(good.read_bytes()[:-50])  # binary body cut short
    with pytest.raises(PointCloudFileError, match="truncated or corrupt"):
        read_points(tmp_path / "cut.ply")
    with pytest.raises(PointCloudFileError, match="junk.pcd' is not a PCD file: no header ending in a DATA line"):
        read_points(tmp_path / "junk.pcd")
    with pytest.raises(PointCloudFileError, match="line 2 is not numeric"):
        read_points(tmp_path / "words.xyz")


# --- the real files of ../shared/data ---------------------------------------------------------


def test_real_3dmatch_pth(shared_data):
    pair = shared_data / "3dmatch" / "pairs" / "regtr_redkitchen_0_5"
    gt = json.loads((pair / "gt.json").read_text())
    pts = read_points(pair / gt["source"]["file"])
    assert pts.shape == (gt["source"]["num_points"], 3)
    raw = torch.load(pair / gt["source"]["file"], weights_only=False)
    np.testing.assert_array_equal(pts, raw)
    assert 0.5 < np.median(pts[:, 2]) < 3.5  # camera frame, metres


def test_real_bunny_ply(shared_data):
    # ASCII PLY with an extra range_grid element: compare the first vertices with the text itself.
    path = shared_data / "stanford_bunny" / "pairs" / "bun045_to_bun000" / "bun000.ply"
    lines = path.read_text().splitlines()
    n = int(next(l for l in lines if l.startswith("element vertex")).split()[-1])
    start = lines.index("end_header") + 1
    first = np.array([[float(v) for v in lines[start + i].split()[:3]] for i in range(5)])
    pts = read_points(path)
    assert pts.shape == (n, 3) == (40256, 3)
    np.testing.assert_allclose(pts[:5], first, atol=1e-7)


def test_real_teaser_ply_header(shared_data):
    # the big binary PLY: parse its header and first vertices by hand and compare
    path = shared_data / "3dmatch" / "pairs" / "teaser_fullres_redkitchen_0_4" / "cloud_bin_0.ply"
    with open(path, "rb") as fh:
        head = fh.read(4096)
    end = head.index(b"end_header\n") + len(b"end_header\n")
    header = head[:end].decode().splitlines()
    assert "format binary_little_endian 1.0" in header
    n = int(next(l for l in header if l.startswith("element vertex")).split()[-1])
    first = np.frombuffer(head[end : end + 12 * 4], dtype="<f4").reshape(4, 3)
    pts = read_points(path)
    assert pts.shape == (n, 3) == (258342, 3)
    np.testing.assert_array_equal(pts[:4], first.astype(np.float64))


def test_real_kitti_bin(shared_data):
    path = shared_data / "kitti" / "pairs" / "torchpoints3d_000186_to_000200" / "000186.bin"
    raw = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    pts = read_points(path)
    assert pts.shape == (123849, 3)
    np.testing.assert_array_equal(pts, raw[:, :3])
    assert np.all((raw[:, 3] >= 0) & (raw[:, 3] <= 1))  # the dropped column is reflectance

"""The KITTI protocol end to end with the FPFH baseline on real Velodyne scans (../shared/data,
torch-points3d 186 -> 200, voxelised at 0.3 m) in GeoTransformer's layout. The scans have no
public ground truth; their ICP estimate stands in for it: this checks the protocol (RRE, RTE in
cm, RR with RRE < 5 deg and RTE < 2 m, means over the successful pairs), not accuracy."""

import json

import numpy as np
import pytest

from oaaformer.data.formats import read_velodyne_bin, write_geotr_kitti_pkl
from oaaformer.eval import main
from oaaformer.metrics import kitti_metrics
from oaaformer.ops import grid_subsample

PAIR = "kitti/pairs/torchpoints3d_000186_to_000200"


@pytest.fixture(scope="module")
def kitti_root(shared_data, tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti")
    (root / "downsampled" / "08").mkdir(parents=True)
    for frame in (186, 200):
        pts = read_velodyne_bin(shared_data / PAIR / f"000{frame}.bin")
        sub = grid_subsample(pts, np.array([len(pts)]), 0.3)[0]
        np.save(root / "downsampled" / "08" / f"{frame:06d}.npy", np.asarray(sub, np.float32))
    T = np.array(
        json.loads((shared_data / PAIR / "transform_estimate.json").read_text())["T_source_to_target_ESTIMATED"]
    )
    (root / "metadata").mkdir()
    write_geotr_kitti_pkl(root / "metadata" / "test.pkl", [dict(seq=8, ref_frame=200, src_frame=186, transform=T)])
    return root, T


@pytest.mark.open3d
def test_kitti_protocol_with_fpfh(kitti_root, tmp_path, capsys):
    root, T_gt = kitti_root
    out = tmp_path / "k.json"
    argv = [
        "--benchmark",
        "kitti",
        "--data-root",
        str(root),
        "--method",
        "fpfh",
        "--estimator",
        "fsr",
        "--device",
        "cpu",
        "--no-progress",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "RTE (cm)" in text and "RRE (deg)" in text and "KITTI" in text
    res = json.loads(out.read_text())
    (row,) = res["pairs"]
    assert row["scene"] == "seq08" and row["src_frame"] == 186 and row["ref_frame"] == 200
    T_est = np.array(row["transform_est"])
    rre = np.degrees(np.arccos(np.clip((np.trace(T_est[:3, :3].T @ T_gt[:3, :3]) - 1) / 2, -1, 1)))
    rte = np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3])
    assert row["rre"] == pytest.approx(rre, abs=1e-6) and row["rte"] == pytest.approx(rte, rel=1e-9)
    assert row["rr"] == float(rre < 5 and rte < 2)
    want = kitti_metrics([rre], [rte])
    s = res["summary"]
    assert s["rr"] == want["rr"]
    if want["num_success"]:
        assert s["rte_cm"] == pytest.approx(100 * rte, rel=1e-9) and s["rre"] == pytest.approx(rre, abs=1e-6)
    else:
        assert s["rte_cm"] is None and s["rre"] is None

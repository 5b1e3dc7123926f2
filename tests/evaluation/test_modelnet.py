"""The ModelNet / ModelLoNet protocol end to end with the FPFH baseline on a tiny h5 tree in the
real layout (shape_names.txt with the real 40 names, test_files.txt, ply_data_test0.h5): RRE, RTE
and the modified Chamfer distance in the results equal a brute-force recomputation."""

import json

import numpy as np
import pytest

from oaaformer.data import ModelNet
from oaaformer.data.synthetic_objects import generate_object
from oaaformer.eval import main

h5py = pytest.importorskip("h5py", reason="h5py is needed to write the test h5 file")


@pytest.fixture(scope="module")
def modelnet_root(shared_data, tmp_path_factory):
    root = tmp_path_factory.mktemp("modelnet40_ply_hdf5_2048")
    names = (shared_data / "modelnet/metadata/predator/modelnet40_all.txt").read_text().split()
    (root / "shape_names.txt").write_text("\n".join(names) + "\n")
    half2 = sorted(names)[20:]  # the test categories
    rng = np.random.default_rng(5)
    data = np.stack([generate_object(rng)[0] for _ in range(3)]).astype(np.float32)
    labels = np.array([[names.index(half2[k])] for k in range(3)], np.uint8)
    with h5py.File(root / "ply_data_test0.h5", "w") as f:
        f["data"], f["normal"], f["label"] = data, np.zeros_like(data), labels
    (root / "test_files.txt").write_text("data/modelnet40_ply_hdf5_2048/ply_data_test0.h5\n")
    return root


def _brute_cd(src, ref, raw, T_est, T_gt):
    def mean_min_sq(a, b):
        return np.mean(np.min(((a[:, None] - b[None]) ** 2).sum(-1), axis=1))

    A = T_est @ np.linalg.inv(T_gt)
    return mean_min_sq(src @ T_est[:3, :3].T + T_est[:3, 3], raw) + mean_min_sq(ref, raw @ A[:3, :3].T + A[:3, 3])


@pytest.mark.open3d
@pytest.mark.parametrize("bench,overlap", [("modelnet", "normal"), ("modellonet", "lo")])
def test_modelnet_protocol_with_fpfh(modelnet_root, tmp_path, capsys, bench, overlap):
    out = tmp_path / "m.json"
    argv = [
        "--benchmark",
        bench,
        "--data-root",
        str(modelnet_root),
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
    assert "RRE (deg)" in text and "CD" in text and ("ModelLoNet" if overlap == "lo" else "ModelNet") in text
    res = json.loads(out.read_text())
    assert res["summary"]["num_pairs"] == 3 and res["protocol"] == "modelnet"
    ds = ModelNet(modelnet_root, split="test", overlap=overlap)
    rre, rte, cd = [], [], []
    for row in res["pairs"]:
        item = ds[row["index"]]
        T_est, T_gt = np.array(row["transform_est"]), item["transform"]
        D = np.linalg.inv(T_gt) @ T_est
        rre.append(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))))
        rte.append(np.linalg.norm(D[:3, 3]))
        cd.append(
            _brute_cd(
                item["src_points"].astype(np.float64),
                item["ref_points"].astype(np.float64),
                item["raw_points"].astype(np.float64),
                T_est,
                T_gt,
            )
        )
        assert row["cd"] == pytest.approx(cd[-1], rel=1e-5)
    s = res["summary"]
    assert s["rre_iso"] == pytest.approx(np.mean(rre), rel=1e-6, abs=1e-6)
    assert s["rte_iso"] == pytest.approx(np.mean(rte), rel=1e-6)
    assert s["cd"] == pytest.approx(np.mean(cd), rel=1e-5)

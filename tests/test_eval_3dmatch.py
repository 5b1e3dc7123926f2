"""The 3DMatch protocol end to end on a real fragment pair (redkitchen 0-5 from ../shared/data),
plain and rotated, with the FPFH baseline: the RMSE / RR in the results equal an independent
computation from the real gt.log / gt.info files."""
import json
import math

import numpy as np
import pytest

from oaaformer.eval import main
from oaaformer.metrics import info_rmse_squared

from .metrics._helpers import read_blocks

SCENE = "7-scenes-redkitchen"


@pytest.fixture(scope="module")
def tree(shared_data, tmp_path_factory):
    """A 3DMatch test tree (GeoTr layout) holding the one real pair whose fragments are shared."""
    return _build_tree(tmp_path_factory.mktemp("3dm"), shared_data)


def _build_tree(root, shared_data):
    frag = root / "data" / "test" / SCENE
    frag.mkdir(parents=True)
    for k in (0, 5):
        (frag / f"cloud_bin_{k}.pth").symlink_to(shared_data / "3dmatch/pairs/regtr_redkitchen_0_5" / f"cloud_bin_{k}.pth")
    bench = root / "metadata" / "benchmarks" / "3DMatch" / SCENE
    bench.mkdir(parents=True)
    src = shared_data / "3dmatch/benchmarks/3DMatch" / SCENE
    for name, rows in (("gt.log", 4), ("gt.info", 6)):
        lines = [ln for ln in (src / name).read_text().splitlines() if ln.strip()]
        for k in range(0, len(lines), rows + 1):
            if lines[k].split()[:2] == ["0", "5"]:
                (bench / name).write_text("\n".join(lines[k:k + rows + 1]) + "\n")
    (bench / "gt_overlap.log").write_text((src / "gt_overlap.log").read_text())
    T_gt = read_blocks(src / "gt.log", 4)[(0, 5)]
    info = read_blocks(src / "gt.info", 6)[(0, 5)]
    return root, T_gt, info


@pytest.mark.parametrize("rotated", [False, True])
def test_3dmatch_protocol_on_a_real_pair(tree, tmp_path, capsys, rotated):
    root, T_gt, info = tree
    out = tmp_path / "r.json"
    argv = ["--benchmark", "3dmatch", "--data-root", str(root), "--method", "fpfh", "--estimator", "fsr",
            "--device", "cpu", "--no-progress", "--out", str(out),
            "--set", "backbone.init_voxel_size=0.05"]  # FPFH at 5 cm: faster, still a real pair
    argv += ["--rotated"] if rotated else []
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "3DMatch" + ("-rot" if rotated else "") in text and "RR (%)" in text
    res = json.loads(out.read_text())
    (row,) = res["pairs"]
    assert row["scene"] == SCENE and row["key3"] == [SCENE, 0, 5]
    T_est = np.array(row["transform_est"])
    (entry,) = (out.parent / ".eval_cache").glob("*/pairs/*.npz")
    z = np.load(entry)
    if rotated:
        AQ, AP = np.eye(4), np.eye(4)
        AQ[:3, :3], AP[:3, :3] = z["rotation_ref"], z["rotation_src"]
        np.testing.assert_allclose(z["transform_gt"], AQ @ T_gt @ AP.T, atol=1e-9)
        T_plain = np.linalg.inv(AQ) @ T_est @ AP
    else:
        np.testing.assert_allclose(z["transform_gt"], T_gt, atol=1e-12)
        T_plain = T_est
    e2 = info_rmse_squared(T_plain, T_gt, info)
    assert row["rmse"] == pytest.approx(math.sqrt(e2), rel=1e-9)
    assert row["rr"] == float(e2 < 0.04)
    assert res["summary"]["rr"] == row["rr"] and res["summary"]["num_rr_pairs"] == 1
    assert res["summary"]["per_scene"][SCENE]["rr"] == row["rr"]
    assert res["summary"]["fmr"] == float(row["ir"] >= 0.05)


def test_a_benchmark_file_fixed_in_place_is_read_again(shared_data, tmp_path):
    """The cache holds each pair's ground truth; replacing gt.info in place (SPEC §9.1's remedy for
    a bad entry), even with the same size and mtime, must not leave the old Σ in use."""
    import os
    import re

    root, T_gt, info = _build_tree(tmp_path / "3dm", shared_data)
    argv = ["--benchmark", "3dmatch", "--data-root", str(root), "--method", "fpfh", "--estimator", "fsr",
            "--device", "cpu", "--no-progress", "--out", str(tmp_path / "r.json"),
            "--set", "backbone.init_voxel_size=0.05"]
    assert main(argv) == 0
    first = json.loads((tmp_path / "r.json").read_text())["pairs"][0]
    assert math.isfinite(first["rmse"])
    gt_info = root / "metadata" / "benchmarks" / "3DMatch" / SCENE / "gt.info"
    st = gt_info.stat()
    lines = gt_info.read_text().splitlines()
    zeroed = [lines[0]] + [re.sub(r"[1-9]", "0", ln) for ln in lines[1:]]  # same size
    gt_info.write_text("\n".join(zeroed) + "\n")          # the all-zero entry of the Predator copy
    os.utime(gt_info, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert gt_info.stat().st_size == st.st_size
    with pytest.warns(UserWarning, match="Sigma_00 = 0"):
        assert main(argv) == 0
    second = json.loads((tmp_path / "r.json").read_text())["pairs"][0]
    assert second["rmse"] is None and second["rr"] == 0.0   # Σ_00 = 0: a failure, not the cached Σ
    assert len(list((tmp_path / ".eval_cache").glob("*/pairs/*.npz"))) == 2

"""gt.log / gt.info / gt_overlap.log and pkl metadata readers on the real files, and bad input."""

import json
import pickle

import numpy as np
import pytest
import torch

from oaaformer.data import formats as F


def _bench_files(shared_data, name):
    return sorted((shared_data / "3dmatch").glob(f"benchmarks*/*/*/{name}"))


def test_gt_log_round_trip_real_files(shared_data, tmp_path):
    files = _bench_files(shared_data, "gt.log")
    assert len(files) == 16
    total = {"3DMatch": 0, "3DLoMatch": 0}
    for path in files:
        log = F.read_gt_log(path)
        total[path.parent.parent.name] += len(log.pairs)
        # independent parse: whitespace-split numbers, 5 per block header + 4 rows
        nums = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
        assert len(nums) == 5 * len(log.pairs)
        np.testing.assert_array_equal(log.pairs[0], [int(nums[0][0]), int(nums[0][1])])
        np.testing.assert_array_equal(log.matrices[-1], np.array(nums[-4:], float))
        out = tmp_path / "gt.log"
        F.write_gt_log(out, log.pairs, log.num_fragments, log.matrices)
        back = F.read_gt_log(out)
        for a, b in zip(log, back):
            np.testing.assert_array_equal(a, b)  # exact: repr() round-trips float64
    assert total == {"3DMatch": 1623, "3DLoMatch": 1781}  # the benchmarks' pair counts


def test_gt_info_and_overlap_round_trip_real_files(shared_data, tmp_path):
    for path in _bench_files(shared_data, "gt.info"):
        info = F.read_gt_info(path)
        assert info.matrices.shape[1:] == (6, 6)
        np.testing.assert_allclose(info.matrices, np.swapaxes(info.matrices, 1, 2), atol=1e-3)  # symmetric
        out = tmp_path / "gt.info"
        F.write_gt_info(out, info.pairs, info.num_fragments, info.matrices)
        for a, b in zip(info, F.read_gt_info(out)):
            np.testing.assert_array_equal(a, b)
    for path in _bench_files(shared_data, "gt_overlap.log"):
        pairs, ov = F.read_gt_overlap(path)
        assert len(pairs) == len(ov) > 0 and ((ov >= 0) & (ov <= 1)).all()
        out = tmp_path / "gt_overlap.log"
        F.write_gt_overlap(out, pairs, ov)
        p2, o2 = F.read_gt_overlap(out)
        np.testing.assert_array_equal(p2, pairs)
        np.testing.assert_array_equal(o2, ov)


def test_gt_values_match_gt_json(shared_data):
    g = json.loads((shared_data / "3dmatch/pairs/regtr_redkitchen_0_5/gt.json").read_text())
    bench = shared_data / "3dmatch/benchmarks/3DMatch/7-scenes-redkitchen"
    log = F.read_gt_log(bench / "gt.log")
    k = log.lookup()[(0, 5)]
    assert log.num_fragments[k] == 60
    np.testing.assert_allclose(log.matrices[k], g["T_source_to_target"], atol=1e-12)
    info = F.read_gt_info(bench / "gt.info")
    np.testing.assert_allclose(info.matrices[info.lookup()[(0, 5)]], g["info_matrix_6x6_gt_info"], atol=1e-9)
    pairs, ov = F.read_gt_overlap(bench / "gt_overlap.log")
    assert ov[[tuple(p) for p in pairs.tolist()].index((0, 5))] == pytest.approx(0.4651)


def test_geotr_variant_info_fixes_zero_matrix(shared_data):
    rel = "3DLoMatch/sun3d-home_md-home_md_scan9_2012_sep_30/gt.info"
    pred = F.read_gt_info(shared_data / "3dmatch/benchmarks" / rel)
    geo = F.read_gt_info(shared_data / "3dmatch/benchmarks_geotransformer_variant" / rel)
    assert not pred.matrices[pred.lookup()[(23, 25)]].any()
    assert geo.matrices[geo.lookup()[(23, 25)]][0, 0] == 2.0


def test_pkl_formats_agree(shared_data):
    """GeoTr and Predator pkls list the same pairs with the same transforms (README)."""
    m = shared_data / "3dmatch/metadata"
    for geo_name, pred_name, n in (("3DMatch.pkl", "3DMatch.pkl", 1623), ("val.pkl", "val_info.pkl", 1331)):
        geo = F.read_geotr_3dmatch_pkl(m / "geotransformer" / geo_name)
        pred = F.read_predator_3dmatch_pkl(m / "predator" / pred_name)
        assert len(geo) == len(pred) == n
        key = lambda r: (r["scene"], r["ref_frame"], r["src_frame"])  # noqa: E731
        pred_at = {key(r): r for r in pred}
        assert set(pred_at) == {key(r) for r in geo}
        for r in geo[::50]:
            np.testing.assert_allclose(pred_at[key(r)]["transform"], r["transform"], atol=1e-9)
            assert r["ref_path"].endswith(f"cloud_bin_{r['ref_frame']}.pth")
        # auto-detection picks the right reader
        assert len(F.read_3dmatch_metadata(m / "predator" / pred_name)) == n
    # gt.log and the pkl describe the same motion (pkl rotations differ by <= 1.1e-3, README)
    log = F.read_gt_log(shared_data / "3dmatch/benchmarks/3DMatch/7-scenes-redkitchen/gt.log")
    geo = {
        (r["scene"], r["ref_frame"], r["src_frame"]): r
        for r in F.read_geotr_3dmatch_pkl(m / "geotransformer/3DMatch.pkl")
    }
    for (i, j), T in zip(log.pairs[:20], log.matrices[:20]):
        np.testing.assert_allclose(geo[("7-scenes-redkitchen", i, j)]["transform"], T, atol=2e-3)


def test_kitti_pkl_and_text_files(shared_data, tmp_path):
    recs = F.read_geotr_kitti_pkl(shared_data / "kitti/metadata/geotransformer/test.pkl")
    assert len(recs) == 555 and recs[0]["seq"] == 8 and recs[0]["ref_frame"] > recs[0]["src_frame"]
    F.write_geotr_kitti_pkl(tmp_path / "t.pkl", recs)
    back = F.read_geotr_kitti_pkl(tmp_path / "t.pkl")
    assert [(r["seq"], r["ref_frame"], r["src_frame"]) for r in back] == [
        (r["seq"], r["ref_frame"], r["src_frame"]) for r in recs
    ]
    np.testing.assert_array_equal(back[7]["transform"], recs[7]["transform"])
    poses = F.read_kitti_poses(shared_data / "kitti/metadata/poses/04.txt")
    assert poses.shape == (271, 4, 4) and (poses[:, 3] == [0, 0, 0, 1]).all()
    np.testing.assert_allclose(poses[0, :3, :3], np.eye(3), atol=1e-5)
    calib = F.read_kitti_calib(shared_data / "kitti/metadata/calib/00_calib.txt")
    assert set(calib) == {"P0", "P1", "P2", "P3", "Tr"}
    np.testing.assert_allclose(calib["Tr"][0, :2], [4.276802385584e-04, -9.999672484946e-01])
    scan = F.read_velodyne_bin(shared_data / "kitti/pairs/torchpoints3d_000186_to_000200/000186.bin")
    assert scan.shape == (123849, 3) and scan.dtype == np.float32


def test_load_fragment_real_pth(shared_data):
    pts = F.load_fragment(shared_data / "3dmatch/pairs/regtr_redkitchen_0_5/cloud_bin_5.pth")
    raw = torch.load(shared_data / "3dmatch/pairs/regtr_redkitchen_0_5/cloud_bin_5.pth", weights_only=False)
    assert pts.shape == (19084, 3) and pts.dtype == np.float32
    np.testing.assert_array_equal(pts, np.asarray(raw, np.float32))


# ------------------------------------------------------------------------------------------ bad input

GOOD_LOG = "0\t1\t60\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n0 2 60\n1 0 0 0\n0 1 0 0\n0 0 1 0.5\n0 0 0 1\n"


@pytest.mark.parametrize(
    "text,line,what",
    [
        (GOOD_LOG.replace("0 0 1 0.5", "0 0 1"), 9, "expected 4 finite numbers"),
        (GOOD_LOG.replace("0 0 1 0.5", "0 0 x 0.5"), 9, "expected 4 finite numbers"),
        (GOOD_LOG.replace("0 2 60", "0 2"), 6, "expected a header"),
        (GOOD_LOG.replace("0 0 1 0.5", "0 0 1 nan"), 9, "finite"),
        (GOOD_LOG + "3 4 60\n1 0 0 0\n", 12, "blocks of 5 lines"),
    ],
)
def test_gt_log_bad_line_names_file_and_line(tmp_path, text, line, what):
    path = tmp_path / "gt.log"
    path.write_text(text)
    with pytest.raises(ValueError, match=what) as exc:
        F.read_gt_log(path)
    assert f"{path}:{line}:" in str(exc.value)


def test_gt_log_good_and_missing(tmp_path):
    path = tmp_path / "gt.log"
    path.write_text(GOOD_LOG)
    log = F.read_gt_log(path)
    assert log.pairs.tolist() == [[0, 1], [0, 2]] and log.matrices[1, 2, 3] == 0.5
    with pytest.raises(FileNotFoundError, match=r"expected a gt.log file at .*missing.log"):
        F.read_gt_log(tmp_path / "missing.log")


def test_gt_overlap_bad_line(tmp_path):
    path = tmp_path / "gt_overlap.log"
    path.write_text("0,1,0.5\n0,2\n")
    with pytest.raises(ValueError, match=rf"{path}:2: expected 'id0,id1,overlap'"):
        F.read_gt_overlap(path)


def test_bad_pickles(tmp_path):
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match="not a readable pickle"):
        F.read_3dmatch_metadata(bad)
    wrong = tmp_path / "wrong.pkl"
    wrong.write_bytes(pickle.dumps([{"scene_name": "s", "frag_id0": 0}]))
    with pytest.raises(ValueError, match=r"entry 0: expected keys .* missing \['frag_id1'"):
        F.read_geotr_3dmatch_pkl(wrong)
    pred = tmp_path / "pred.pkl"
    pred.write_bytes(
        pickle.dumps({"src": ["test/s/cloud_bin_1.pth"], "tgt": [], "rot": [np.eye(3)], "trans": [np.zeros((3, 1))]})
    )
    with pytest.raises(ValueError, match="expected 1 entries in 'tgt'"):
        F.read_predator_3dmatch_pkl(pred)


def test_corrupt_point_files(tmp_path):
    bad = tmp_path / "cloud_bin_0.pth"
    bad.write_bytes(b"\x00garbage")
    with pytest.raises(ValueError, match=r"cloud_bin_0.pth is corrupt: expected a saved \(N,3\) point array"):
        F.load_fragment(bad)
    wrong = tmp_path / "cloud_bin_1.pth"
    torch.save(np.zeros((10, 2)), wrong)
    with pytest.raises(ValueError, match=r"expected a point \(N,3\) numeric array, got ndarray of shape \(10, 2\)"):
        F.load_fragment(wrong)
    with pytest.raises(FileNotFoundError, match="expected .*cloud_bin_9.pth"):
        F.load_fragment(tmp_path / "cloud_bin_9.pth")
    scan = tmp_path / "000000.bin"
    np.zeros(10, np.float32).tofile(scan)
    with pytest.raises(ValueError, match="multiple of 16 bytes"):
        F.read_velodyne_bin(scan)
    poses = tmp_path / "00.txt"
    poses.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(ValueError, match=rf"{poses}:2: expected 12 finite numbers"):
        F.read_kitti_poses(poses)


def test_load_fragment_ply_full_resolution(shared_data):
    """The TEASER full-resolution fragment (.ply, read without Open3D); RegTR's cloud_bin_0.pth is
    an exact subset of it (README)."""
    full = F.load_fragment(shared_data / "3dmatch/pairs/teaser_fullres_redkitchen_0_4/cloud_bin_0.ply")
    sub = F.load_fragment(shared_data / "3dmatch/pairs/regtr_redkitchen_0_5/cloud_bin_0.pth")
    assert full.shape == (258342, 3) and full.dtype == np.float32
    rows = lambda a: {r.tobytes() for r in np.ascontiguousarray(a)}  # noqa: E731
    assert rows(sub) <= rows(full)

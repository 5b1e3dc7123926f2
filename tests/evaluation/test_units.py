"""Unit tests of the evaluation pieces that need no network: cache, #samples selection, per-pair
scoring (rotated benchmarks), summaries and report writers."""

import csv
import json
import math
import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from oaaformer import metrics as M
from oaaformer.config import load_config
from oaaformer.evaluation.cache import OutputCache, run_key
from oaaformer.evaluation.pose import select_top, surrogate_features
from oaaformer.evaluation.report import csv_paths, format_table, write_csv, write_json
from oaaformer.evaluation.scoring import score_pair, summarize, unrotate


def _T(R=None, t=(0, 0, 0)):
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def test_cache_roundtrip_and_key(tmp_path):
    c = OutputCache(tmp_path, {"weights_sha256": "abc", "benchmark": "synthetic"})
    assert c.load(0) is None and c.misses == 1
    arrays = {"corr_scores": np.arange(5, dtype=np.float32), "coarse_matches": np.ones((3, 2), np.int64)}
    c.store(0, arrays, {"scene": "s", "model_s": 0.5})
    got, meta = c.load(0)
    assert meta == {"scene": "s", "model_s": 0.5}
    np.testing.assert_array_equal(got["corr_scores"], arrays["corr_scores"])
    assert got["coarse_matches"].dtype == np.int64
    assert not list(c.dir.rglob(".tmp_*"))  # atomic writes leave no temporaries
    assert json.loads((c.dir / "meta.json").read_text())["weights_sha256"] == "abc"
    # another material (other weights) is another key / folder
    other = OutputCache(tmp_path, {"weights_sha256": "abd", "benchmark": "synthetic"})
    assert other.key != c.key and other.load(0) is None
    assert run_key({"a": 1, "b": 2}) == run_key({"b": 2, "a": 1})
    # a corrupt entry is a miss (recomputed), not a crash
    (c.dir / "pairs" / "000000.npz").write_bytes(b"not a zip")
    assert c.load(0) is None
    disabled = OutputCache(tmp_path, {"x": 1}, enabled=False)
    disabled.store(0, arrays, {})
    assert disabled.load(0) is None and not disabled.dir.exists()


def test_select_top_keeps_highest_scores_stably():
    arrays = {
        "corr_scores": np.array([0.2, 0.9, 0.5, 0.9, 0.1], np.float32),
        "src_corr_points": np.arange(15, dtype=np.float32).reshape(5, 3),
        "ref_corr_points": np.zeros((5, 3), np.float32),
        "corr_patch": np.arange(5),
    }
    sel = select_top(arrays, 3)
    assert sel["corr_patch"].tolist() == [1, 3, 2]
    np.testing.assert_array_equal(sel["src_corr_points"], arrays["src_corr_points"][[1, 3, 2]])
    assert len(select_top(arrays, 5000)["corr_scores"]) == 5  # all of C when |C| < N


def test_surrogate_features_keep_the_feature_distance(rng):
    a = rng.normal(size=(50, 32))
    b = rng.normal(size=(50, 32))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    d2 = np.sum((a - b) ** 2, axis=1)
    fs, fr = surrogate_features(d2)
    np.testing.assert_allclose(np.sum((fs - fr) ** 2, axis=1), d2, rtol=1e-6)


def _record(rng, T_gt, n=200, inlier_frac=0.6, noise=0.02):
    src = rng.uniform(-1, 1, (n, 3))
    ref = src @ T_gt[:3, :3].T + T_gt[:3, 3] + rng.normal(0, noise, (n, 3))
    k = int(n * (1 - inlier_frac))
    ref[:k] = rng.uniform(-1, 1, (k, 3))
    return {"src_corr_points": src, "ref_corr_points": ref, "corr_scores": rng.uniform(size=n), "transform_gt": T_gt}


def test_score_pair_rotated_equals_unrotated(rng):
    cfg = load_config("3dmatch")
    T_gt = _T(Rotation.random(random_state=1).as_matrix(), (0.3, -0.2, 0.5))
    T_est = T_gt @ _T(Rotation.from_rotvec([0.02, -0.01, 0.03]).as_matrix(), (0.05, 0.02, -0.04))
    # an anisotropic info matrix, built like gt.info from points in front of the camera
    info = np.zeros((6, 6))
    for x, y, z in rng.uniform(-1, 1, (300, 3)) + [0.2, -0.1, 2.0]:
        J = np.array([[1, 0, 0, 0, 2 * z, -2 * y], [0, 1, 0, -2 * z, 0, 2 * x], [0, 0, 1, 2 * y, -2 * x, 0]])
        info += J.T @ J
    plain = _record(rng, T_gt)
    plain["info"] = info
    A_Q = Rotation.random(random_state=7).as_matrix()
    A_P = Rotation.random(random_state=8).as_matrix()
    TQ, TP = _T(A_Q), _T(A_P)
    rot = {
        "src_corr_points": plain["src_corr_points"] @ A_P.T,
        "ref_corr_points": plain["ref_corr_points"] @ A_Q.T,
        "corr_scores": plain["corr_scores"],
        "transform_gt": TQ @ T_gt @ TP.T,
        "info": info,
        "transform_gt_benchmark": T_gt,
        "rotation_ref": A_Q,
        "rotation_src": A_P,
    }
    T_est_rot = TQ @ T_est @ TP.T
    np.testing.assert_allclose(unrotate(T_est_rot, A_Q, A_P), T_est, atol=1e-12)
    a = score_pair(plain, {}, plain, T_est, "3dmatch", cfg)
    b = score_pair(rot, {}, rot, T_est_rot, "3dmatch", cfg)
    want = math.sqrt(M.info_rmse_squared(T_est, T_gt, info))
    assert a["rmse"] == pytest.approx(want, rel=1e-9) and b["rmse"] == pytest.approx(want, rel=1e-9)
    for key in ("ir", "fmr", "rr", "rre", "rte"):
        assert a[key] == pytest.approx(b[key], abs=1e-9), key
    assert a["ir"] == pytest.approx(M.inlier_ratio(plain["src_corr_points"], plain["ref_corr_points"], T_gt, 0.1))
    # Without un-rotation the protocol would be applied in the wrong frames (different RMSE).
    assert math.sqrt(M.info_rmse_squared(T_est_rot, rot["transform_gt"], info)) != pytest.approx(want, rel=1e-3)


def test_summary_3dmatch_per_scene_and_pair_filter():
    cfg = load_config("3dmatch")
    rows = []
    spec = [
        ("a", 0, 2, 0.3, 1.0),
        ("a", 0, 3, 0.01, 0.0),
        ("a", 5, 6, 0.5, 0.0),  # (5,6): FMR only
        ("b", 1, 4, 0.2, 1.0),
    ]
    for s, i0, i1, ir, rr in spec:
        rows.append(
            {
                "scene": s,
                "key3": (s, i0, i1),
                "ir": ir,
                "fmr": float(ir >= 0.05),
                "rr": rr,
                "rmse": 0.1 if rr else 1.0,
                "rre": 1.0,
                "rte": 0.05,
                "rre_iso": 1.0,
                "rte_iso": 0.05,
            }
        )
    s = summarize(rows, "3dmatch", cfg)
    assert s["fmr"] == pytest.approx((2 / 3 + 1.0) / 2)
    assert s["ir"] == pytest.approx(((0.3 + 0.01 + 0.5) / 3 + 0.2) / 2)
    assert s["rr"] == pytest.approx((0.5 + 1.0) / 2) and s["num_rr_pairs"] == 3
    assert s["per_scene"]["a"]["rr"] == pytest.approx(0.5)
    assert "rr_by_overlap" not in s  # these rows carry no GT overlap
    for r, ov in zip(rows, (0.35, 0.15, 0.12, 0.6)):
        r["overlap"] = ov
    bands = summarize(rows, "3dmatch", cfg)["rr_by_overlap"]
    # only the RR pairs: (5, 6) is consecutive, so its 0.12 is not counted in [0.1, 0.2)
    assert [(b["low"], b["pairs"], b["rr"]) for b in bands] == [(0.1, 1, 0.0), (0.3, 1, 1.0), (0.5, 1, 1.0)]


def test_summary_kitti_and_modelnet():
    cfg = load_config("kitti")
    rows = [
        {
            "scene": "seq08",
            "key3": ("seq08", 0, 2),
            "ir": 0.5,
            "fmr": 1.0,
            "rre": r,
            "rte": t,
            "rr": 0.0,
            "rre_iso": r,
            "rte_iso": t,
        }
        for r, t in [(1.0, 0.1), (6.0, 0.1), (0.5, 0.3)]
    ]
    s = summarize(rows, "kitti", cfg)
    assert s["rr"] == pytest.approx(2 / 3) and s["rre"] == pytest.approx(0.75)
    assert s["rte_cm"] == pytest.approx(20.0)
    cfgm = load_config("modelnet")
    rows = [
        {
            "scene": "all",
            "key3": ("all", i, i + 2),
            "ir": 0.5,
            "fmr": 1.0,
            "rre": 2.0 * i,
            "rte": 0.01,
            "rr": 1.0,
            "rre_iso": 2.0 * i,
            "rte_iso": 0.01 * i,
            "cd": 0.001 * i,
        }
        for i in range(4)
    ]
    s = summarize(rows, "modelnet", cfgm)
    assert s["rre_iso"] == pytest.approx(3.0) and s["rte_iso"] == pytest.approx(0.015)
    assert s["cd"] == pytest.approx(0.0015)


def _result(summary, protocol="3dmatch", pairs=None):
    return {
        "benchmark": "3dmatch",
        "benchmark_title": "3DMatch",
        "protocol": protocol,
        "rotated": False,
        "method": "oaaformer",
        "method_label": "OAAFormer (3dmatch), LGR",
        "estimator": "lgr",
        "samples": 5000,
        "weights": "w.pth",
        "untrained": False,
        "config_name": "3dmatch",
        "version": "0.1.0",
        "git_sha": None,
        "summary": summary,
        "partial": False,
        "timing": {"data_s": 0.1, "model_s": 0.2, "pose_s": 0.01, "cached_model_s": None},
        "cache": {"hits": 0, "model_runs": 2},
        "pairs": pairs or [],
    }


def test_report_table_json_csv(tmp_path):
    summary = {
        "num_pairs": 2,
        "fmr": 0.986,
        "ir": 0.829,
        "rr": 0.942,
        "pir": float("nan"),
        "cd": float("inf"),
        "per_scene": {"a": {"fmr": 1.0, "ir": 0.8, "rr": 1.0}, "b": {"fmr": 0.9, "ir": 0.7, "rr": 0.8}},
    }
    pairs = [
        {"index": 0, "scene": "a", "key3": ["a", 0, 2], "ir": 0.8, "rr": 1.0},
        {"index": 1, "scene": "b", "key3": ["b", 0, 3], "ir": 0.7, "rr": 0.0, "pir": 0.5},
    ]
    res = _result(summary, pairs=pairs)
    text = format_table(res)
    assert "98.6" in text and "82.9" in text and "94.2" in text and "FMR (%)" in text
    assert "model 0.200" in text
    p = write_json(tmp_path / "r.json", res)
    loaded = json.loads(p.read_text(), parse_constant=lambda c: pytest.fail(f"non-strict JSON {c}"))
    assert loaded["summary"]["pir"] is None and loaded["summary"]["rr"] == 0.942
    s_csv, p_csv, sc_csv = write_csv(p, res)
    assert (s_csv, p_csv, sc_csv) == csv_paths(p)
    scenes = list(csv.DictReader(sc_csv.open()))
    assert [r["scene"] for r in scenes] == ["a", "b"] and float(scenes[1]["rr"]) == 0.8
    row = list(csv.DictReader(s_csv.open()))[0]
    for key in ("fmr", "ir", "rr", "pir", "cd", "benchmark", "estimator", "samples", "time_model_s"):
        assert key in row
    assert float(row["rr"]) == 0.942
    prow = list(csv.DictReader(p_csv.open()))
    assert [r["scene"] for r in prow] == ["a", "b"] and prow[1]["pir"] == "0.5" and prow[0]["key3"] == "a 0 2"


def test_report_layouts_per_protocol():
    k = _result({"num_pairs": 1, "rr": 0.998, "rre": 0.24, "rte_cm": 6.6}, "kitti")
    text = format_table(k)
    assert "RTE (cm)" in text and "6.6" in text and "0.24" in text and "99.8" in text
    m = _result({"num_pairs": 1, "rre_iso": 1.484, "rte_iso": 0.016, "cd": 0.00081}, "modelnet")
    text = format_table(m)
    assert "1.484" in text and "0.016" in text and "0.00081" in text
    o = _result(
        {
            "num_pairs": 3,
            "rr": 2 / 3,
            "rr_by_overlap": [
                {"low": 0.0, "high": 0.1, "pairs": 1, "rr": 0.0},
                {"low": 0.5, "high": 1.0, "pairs": 2, "rr": 1.0},
            ],
        },
        "synthetic-objects",
    )
    assert "RR by GT overlap:  [0.0, 0.1) 1 pairs 0.0 %  |  [0.5, 1.0] 2 pairs 100.0 %" in format_table(o)
    u = _result({"num_pairs": 1}, "synthetic-objects")
    u["untrained"] = True
    assert "UNTRAINED (smoke mode)" in format_table(u)


def test_fsr_on_surrogate_features_equals_fsr_on_full_features(rng):
    # The cache keeps ||f^P - f^Q||² instead of the (K, D) features; FSR must not notice.
    from oaaformer.registration import fsr

    T_gt = _T(Rotation.random(random_state=4).as_matrix(), (0.2, 0.1, -0.3))
    rec = _record(rng, T_gt, n=400, inlier_frac=0.3, noise=0.01)
    fs = rng.normal(size=(400, 16))
    fr = fs + rng.normal(0, 0.5, (400, 16))
    fr[:280] = rng.normal(size=(280, 16))  # outliers (the first 70 %) get unrelated features
    fs /= np.linalg.norm(fs, axis=1, keepdims=True)
    fr /= np.linalg.norm(fr, axis=1, keepdims=True)
    full = fsr(rec["src_corr_points"], rec["ref_corr_points"], rec["corr_scores"], fs, fr)
    s1, r1 = surrogate_features(np.sum((fs - fr) ** 2, axis=1))
    sur = fsr(rec["src_corr_points"], rec["ref_corr_points"], rec["corr_scores"], s1, r1)
    np.testing.assert_allclose(sur.transform, full.transform, atol=1e-6)
    assert np.array_equal(sur.inlier_mask, full.inlier_mask)
    assert M.transform_errors(full.transform, T_gt)[0] < 2.0


def test_data_fingerprint_follows_benchmark_files_edited_in_place(tmp_path):
    from oaaformer.evaluation.cache import data_fingerprint

    meta = tmp_path / "metadata" / "3DLoMatch" / "home_md"
    meta.mkdir(parents=True)
    info = meta / "gt.info"
    info.write_text("23 25 60\n0 0 0 0 0 0\n")
    cloud = tmp_path / "data" / "cloud_bin_0.pth"
    cloud.parent.mkdir()
    cloud.write_bytes(b"x" * 64)
    (tmp_path / ".eval_cache").mkdir()
    base = data_fingerprint(tmp_path, metadata_bytes=1024)
    assert data_fingerprint(tmp_path, metadata_bytes=1024) == base
    (tmp_path / ".eval_cache" / "entry.npz").write_bytes(b"ignored")  # our own cache does not count,
    (tmp_path / "run.json").write_text("{}")  # nor an evaluation's outputs
    (tmp_path / "run_pairs.csv").write_text("a\n")
    assert data_fingerprint(tmp_path, metadata_bytes=1024) == base
    st = info.stat()
    info.write_text("23 25 60\n2 0 0 0 0 0\n")  # same size, same mtime,
    os.utime(info, ns=(st.st_atime_ns, st.st_mtime_ns))  # other content
    fixed = data_fingerprint(tmp_path, metadata_bytes=1024)
    assert fixed != base
    os.utime(cloud, ns=(0, 10**18))  # a point cloud: by its mtime
    assert data_fingerprint(tmp_path, metadata_bytes=1024) != fixed

"""tools/tune_pose.py: option parsing, the forward cache and the failure analysis (no network)."""

import dataclasses

import numpy as np
import pytest

from oaaformer.config import load_config


@pytest.fixture(scope="module")
def tune_pose(load_tool):
    return load_tool("tune_pose")


def _rotation_z(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def test_parse_sweep_types_values_like_the_fsr_field(tune_pose):
    assert tune_pose._parse_sweep("k=10,40") == ("k", [10, 40])
    assert tune_pose._parse_sweep("seed_ratio=0.3,1") == ("seed_ratio", [0.3, 1.0])
    assert tune_pose._parse_sweep("cm_length=false,1") == ("cm_length", [False, True])
    assert tune_pose._parse_sweep("nms_radius=0.02") == ("nms_radius", [0.02])  # None default: float
    for bad in ("k", "nope=1", "k="):
        with pytest.raises(SystemExit, match="KEY=V1,V2"):
            tune_pose._parse_sweep(bad)


def test_records_cache_is_reused_only_for_the_same_inputs(tune_pose, tmp_path):
    weights = tmp_path / "w.pth"
    weights.write_bytes(b"weights one")
    cache = tmp_path / "records.pth"
    records = [{"corr_scores": np.arange(3, dtype=np.float32)}]
    key = tune_pose.cache_key(str(weights), "lo", 1, ["point_matching.topk=5"])
    tune_pose.save_records(str(cache), key, records)

    def load(overlap="lo", pairs=1, overrides=("point_matching.topk=5",), path=cache):
        return tune_pose.load_records(str(path), tune_pose.cache_key(str(weights), overlap, pairs, list(overrides)))

    np.testing.assert_array_equal(load()[0]["corr_scores"], records[0]["corr_scores"])
    assert load(overlap="normal") is None
    assert load(pairs=2) is None
    assert load(overrides=()) is None
    weights.write_bytes(b"weights two")  # same path, other contents
    assert load() is None
    assert load(path=tmp_path / "missing.pth", overrides=()) is None


def test_failures_tell_an_outvoting_cluster_from_the_truth(tune_pose, capsys):
    """Pair 0: 40 true matches; 60 matches agree on a pose rotated 30 degrees and outvote them.
    Pair 1: the true cluster is the larger one, so FSR finds it and the pair is no failure."""
    cfg = load_config("synthetic")
    rng = np.random.default_rng(0)

    def record(n_true, n_wrong):
        src = rng.uniform(-1, 1, (n_true + n_wrong, 3))
        ref = src.copy()  # ground truth: the identity
        R = _rotation_z(30.0)
        ref[n_true:] = src[n_true:] @ R.T + np.array([0.3, 0.0, 0.0])
        return {
            "src_corr_points": src.astype(np.float32),
            "ref_corr_points": ref.astype(np.float32),
            "corr_scores": np.ones(len(src), np.float32),
            "transform_gt": np.eye(4),
        }

    pose = dataclasses.replace(cfg.pose, acceptance_radius=0.05)
    tune_pose.print_failures([record(40, 60), record(60, 40)], pose, 0.05, cfg.eval)
    out = capsys.readouterr().out
    assert "pair    0:" in out and "pair    1:" not in out
    assert "inliers true pose   40" in out and "FSR pose   60" in out
    assert "1 FSR failures; in 1 the wrong pose has more inliers" in out


def test_coarse_match_summary_reports_median_and_fallbacks(tune_pose):
    cfg = load_config("synthetic-scenes")
    assert cfg.model.soft_matching
    records = [
        {"coarse_matches": np.zeros((n, 2)), "coarse_fallback": fb}
        for n, fb in ((3, False), (256, True), (400, False), (256, True), (600, False))
    ]
    text = tune_pose.coarse_match_summary(records, cfg)
    assert "median 256 " in text and f"tau={cfg.coarse_matching.tau:g}" in text
    assert "fallback on 2 of 5 pairs" in text
    old = [{"coarse_matches": np.zeros((5, 2))}]  # records cached before the flag was stored
    assert "fallback" not in tune_pose.coarse_match_summary(old, cfg)

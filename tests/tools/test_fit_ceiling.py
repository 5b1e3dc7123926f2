"""tools/fit_ceiling.py: the cloud fit against brute force, and the ambiguity count (no network)."""

import numpy as np
import pytest

from oaaformer.config import load_config


@pytest.fixture(scope="module")
def tool(load_tool):
    return load_tool("fit_ceiling")


def test_cloud_fit_matches_brute_force(tool, z_pose):
    rng = np.random.default_rng(3)
    src, ref = rng.uniform(-1, 1, (300, 3)), rng.uniform(-1, 1, (250, 3))
    T = z_pose(30, [0.1, -0.2, 0.05])
    moved = src @ T[:3, :3].T + T[:3, 3]
    nearest = np.sqrt(((moved[:, None, :] - ref[None, :, :]) ** 2).sum(-1)).min(1)
    for radius in (0.05, 0.1, 0.3):
        assert tool.cloud_fit(src, ref, T, radius) == pytest.approx(np.mean(nearest < radius), abs=1e-12)
    assert tool.cloud_fit(src, src @ T[:3, :3].T + T[:3, 3], T, 1e-9) == 1.0


def test_pair_rows_registered_pair_fits_under_the_truth(tool, z_pose):
    cfg = load_config("synthetic")
    rng = np.random.default_rng(0)
    T_gt = z_pose(20, [0.3, 0.0, 0.0])
    n, n_true = 400, 250
    src = rng.uniform(-1, 1, (n, 3))
    ref = rng.uniform(-1, 1, (n, 3))
    ref[:n_true] = src[:n_true] @ T_gt[:3, :3].T + T_gt[:3, 3]
    record = {
        "src_corr_points": src.astype(np.float32),
        "ref_corr_points": ref.astype(np.float32),
        "corr_scores": np.ones(n, np.float32),
        "corr_feat_sqdist": np.zeros(n, np.float32),
        "corr_patch": np.zeros(n, np.int64),
        "transform_gt": T_gt,
    }
    cloud = rng.uniform(-1, 1, (500, 3))
    item = {"src_points": cloud, "ref_points": cloud @ T_gt[:3, :3].T + T_gt[:3, 3], "overlap": 1.0}
    (row,) = tool.pair_rows([record], [item], cfg.pose, cfg.eval, [0.05])
    assert row["registered"] and row["overlap"] == 1.0
    assert row["fit_gt"] == [1.0] and row["fit_est"][0] > 0.99


def test_summarize_counts_failures_that_fit_at_least_as_well(tool):
    rows = [
        {"registered": True, "overlap": 0.6, "fit_gt": [0.5], "fit_est": [0.5]},
        {"registered": False, "overlap": 0.05, "fit_gt": [0.1], "fit_est": [0.3]},  # ambiguous
        {"registered": False, "overlap": 0.15, "fit_gt": [0.2], "fit_est": [0.2]},  # a tie counts
        {"registered": False, "overlap": 0.25, "fit_gt": [0.3], "fit_est": [0.1]},
    ]  # a plain miss
    text = tool.summarize(rows, [0.05])
    assert "4 pairs, FSR RR 25.0 % (3 failures)" in text
    assert "2 of the 3 failures" in text and "RR <= 50.0 %" in text
    assert "GT overlap [0.0, 0.1):    1 pairs, RR   0.0 %" in text
    assert "GT overlap [0.5, 1.0):    1 pairs, RR 100.0 %" in text


def test_pooled_ceiling_counts_a_wrong_pose_of_any_estimator(tool):
    def row(fit_gt, *cands):
        cands = [{"estimator": e, "registered": ok, "fit_est": [f]} for e, ok, f in cands]
        return {
            "overlap": 0.3,
            "fit_gt": [fit_gt],
            "registered": cands[0]["registered"],
            "fit_est": cands[0]["fit_est"],
            "candidates": cands,
        }

    rows = [
        row(0.4, ("fsr", True, 0.4), ("lgr", False, 0.5)),  # FSR right, LGR's wrong pose fits better
        row(0.4, ("fsr", True, 0.4), ("lgr", False, 0.3)),  # the wrong pose fits worse: decidable
        row(0.2, ("fsr", False, 0.2), ("lgr", False, 0.1)),  # FSR's wrong pose ties the truth
        row(0.5, ("fsr", True, 0.5), ("lgr", True, 0.5)),
    ]  # both right
    assert [tool.ambiguous_by_pool(r, 0) for r in rows] == [True, False, True, False]
    text = tool.summarize(rows, [0.05])
    assert "4 pairs, FSR RR 75.0 % (1 failures)" in text
    assert "1 of the 1 failures" in text and "RR <= 75.0 %" in text  # FSR alone
    assert "fsr+lgr pooled: 2 pairs ambiguous; ceiling RR <= 50.0 %" in text

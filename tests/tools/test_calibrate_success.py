"""tools/calibrate_success.py: the per-pair signals and the flag table (no network)."""

import numpy as np
import pytest

from oaaformer.config import load_config


@pytest.fixture(scope="module")
def tool(load_tool):
    return load_tool("calibrate_success")


def _record(rng, T_gt, T_other, n_true, n_other, n_random):
    """Correspondences: ``n_true`` consistent with ``T_gt``, ``n_other`` with ``T_other``, the rest random."""
    n = n_true + n_other + n_random
    src = rng.uniform(-1.5, 1.5, size=(n, 3))
    ref = rng.uniform(-1.5, 1.5, size=(n, 3))
    for T, sl in ((T_gt, slice(0, n_true)), (T_other, slice(n_true, n_true + n_other))):
        ref[sl] = src[sl] @ T[:3, :3].T + T[:3, 3]
    return {
        "src_corr_points": src.astype(np.float32),
        "ref_corr_points": ref.astype(np.float32),
        "corr_scores": np.ones(n, np.float32),
        "corr_feat_sqdist": np.zeros(n, np.float32),
        "corr_patch": np.zeros(n, np.int64),
        "transform_gt": T_gt,
    }


def test_pair_signals_against_hand_counts(tool, z_pose):
    cfg = load_config("synthetic-scenes")
    rng = np.random.default_rng(0)
    T_gt, T_other = z_pose(20, [0.3, 0, 0]), z_pose(150, [-1.0, 0.5, 0.2])
    ok, margin, old = tool.pair_signals(_record(rng, T_gt, T_other, 300, 100, 200), "fsr", cfg.pose, cfg.eval, 2.0)
    assert ok and old  # the true pose wins; 300 of 600 inliers
    assert margin == pytest.approx(3.0, rel=0.05)  # 300 against the 100 of the competing pose
    # the wrong pose wins by 50: registered False, margin 1.5, the old ratio rule still says success
    ok, margin, old = tool.pair_signals(_record(rng, T_gt, T_other, 100, 150, 200), "fsr", cfg.pose, cfg.eval, 2.0)
    assert not ok and old and margin == pytest.approx(1.5, rel=0.05)


def test_flag_table_counts(tool):
    ok = np.array([True, True, True, False, False])
    table = tool.flag_table(ok, {"rule a": np.array([False, False, True, True, False]), "all": np.ones(5, bool)})
    lines = table.splitlines()
    assert lines[2] == "| rule a | 1 / 2 | 1 / 3 | 66.7 % |"  # kept: 2 successes, 1 failure
    assert lines[3] == "| all | 2 / 2 | 3 / 3 | - |"

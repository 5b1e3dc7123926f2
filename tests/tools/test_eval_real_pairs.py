"""tools/eval_real_pairs.py: the correspondence statistics of its table (no data needed)."""

import numpy as np
import pytest


@pytest.fixture(scope="module")
def tool(load_tool):
    return load_tool("eval_real_pairs")


def test_correspondence_stats_counts_inliers_under_each_pose(tool):
    # 10 correspondences: 4 exact under T_gt (a 1 m shift in x), 6 exact under T_wrong
    # (a 1 m shift in y); hand-counted, radius 0.1 m.
    rng = np.random.default_rng(3)
    src = rng.uniform(-5, 5, size=(10, 3))
    T_gt, T_wrong = np.eye(4), np.eye(4)
    T_gt[0, 3], T_wrong[1, 3] = 1.0, 1.0
    ref = src.copy()
    ref[:4, 0] += 1.0
    ref[4:, 1] += 1.0
    ref[0] += [0.0, 0.0, 0.09]  # still inside 0.1 m
    stats = tool.correspondence_stats(src, ref, T_gt, T_wrong)
    assert stats == {"num_corr": 10, "ir": pytest.approx(0.4), "inliers_gt": 4, "inliers_est": 6}
    ref[0] += [0.0, 0.0, 0.02]  # now 0.11 m off: no longer an inlier
    assert tool.correspondence_stats(src, ref, T_gt, T_gt)["inliers_gt"] == 3


def test_correspondence_stats_of_no_correspondences_is_zero_not_nan(tool):
    empty = np.zeros((0, 3))
    assert tool.correspondence_stats(empty, empty, np.eye(4), np.eye(4)) == {
        "num_corr": 0,
        "ir": 0.0,
        "inliers_gt": 0,
        "inliers_est": 0,
    }

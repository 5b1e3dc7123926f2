import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from oaaformer.metrics import (
    kitti_metrics,
    modified_chamfer_distance,
    overlap_labels_from_corr,
    patch_inlier_ratio,
    patch_overlap_precision,
    per_scene_mean,
    recall_by_overlap,
)

from ._helpers import make_T, rot_axis


def test_kitti_rr_and_means_over_successes():
    res = kitti_metrics([1.0, 4.9, 5.0, 0.5], [0.1, 1.9, 0.1, 2.5])
    assert res["rr"] == pytest.approx(0.5)
    assert res["rre"] == pytest.approx((1.0 + 4.9) / 2)
    assert res["rte_cm"] == pytest.approx((0.1 + 1.9) / 2 * 100)
    assert res["num_success"] == 2
    none = kitti_metrics([10.0], [0.1])
    assert none["rr"] == 0.0 and np.isnan(none["rre"])


def test_chamfer_hand_case():
    X = np.array([[0.0, 0, 0], [5, 0, 0], [0, 5, 0], [0, 0, 5]])
    # T_gt = I, estimate off by 0.1 along x: every nearest squared distance is 0.01.
    cd = modified_chamfer_distance(X[:3], X[1:], X, make_T(t=(0.1, 0, 0)), np.eye(4))
    assert cd == pytest.approx(0.02)
    assert modified_chamfer_distance(X[:3], X[1:], X, np.eye(4), np.eye(4)) == pytest.approx(0.0)


def test_chamfer_against_brute_force(rng):
    X = rng.normal(size=(300, 3))
    T_gt = make_T(Rotation.random(random_state=2).as_matrix(), (0.2, -0.1, 0.4))
    T_est = T_gt @ make_T(rot_axis("x", 4), (0.02, 0, 0.01))
    ref = X[:200] + rng.normal(0, 0.01, (200, 3))
    Tinv = np.linalg.inv(T_gt)
    src = (X[100:] @ Tinv[:3, :3].T + Tinv[:3, 3]) + rng.normal(0, 0.01, (200, 3))

    def mean_min_sq(a, b):
        return np.mean(np.min(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1), axis=1))

    A = T_est @ Tinv
    want = mean_min_sq(src @ T_est[:3, :3].T + T_est[:3, 3], X) + mean_min_sq(ref, X @ A[:3, :3].T + A[:3, 3])
    assert modified_chamfer_distance(src, ref, X, T_est, T_gt) == pytest.approx(want, rel=1e-10)


def test_patch_inlier_ratio_hand_case():
    C = np.array([[0, 1], [2, 3], [4, 5], [0, 2]])
    A = np.array([[0, 1], [4, 5], [7, 7]])
    assert patch_inlier_ratio(C, A) == pytest.approx(0.5)
    assert patch_inlier_ratio(C, A, np.array([0.3, 0.0, 0.1])) == pytest.approx(0.25)
    assert patch_inlier_ratio(np.zeros((0, 2), np.int64), A) == 0.0


def test_patch_overlap_precision_hand_case():
    pop = patch_overlap_precision([0.9, 0.6, 0.4, 0.7], [1, 0, 1, 1], [0.2, 0.8], [0, 1])
    assert pop == pytest.approx((2 / 3 + 1.0) / 2)
    ref, src = overlap_labels_from_corr(np.array([[0, 1], [2, 1]]), 4, 3)
    assert ref.tolist() == [True, False, True, False] and src.tolist() == [False, True, False]


def test_per_scene_mean():
    res = per_scene_mean([1.0, 0.0, 0.0, 1.0, 1.0], ["a", "a", "a", "b", "b"])
    assert res["per_scene"] == {"a": pytest.approx(1 / 3), "b": 1.0}
    assert res["mean"] == pytest.approx(2 / 3) and res["pooled"] == pytest.approx(0.6)


def test_recall_by_overlap_bands():
    # hand-counted: [0, 0.1): 0.05 (miss); [0.1, 0.2): 0.1 (hit), 0.19 (miss); [0.3, 0.5): 0.3, 0.45
    # (hits); [0.5, 1.0]: 1.0 (hit, the last band is closed), 0.5 (miss); NaN is left out
    ov = [0.05, 0.1, 0.19, 0.3, 0.45, 1.0, 0.5, float("nan")]
    ok = [0, 1, 0, 1, 1, 1, 0, 1]
    got = [(b["low"], b["high"], b["pairs"], b["rr"]) for b in recall_by_overlap(ov, ok)]
    assert got == [(0.0, 0.1, 1, 0.0), (0.1, 0.2, 2, 0.5), (0.3, 0.5, 2, 1.0), (0.5, 1.0, 2, 0.5)]
    # one closed band [0, 0.5]: 0.5 is inside, 1.0 is not
    assert recall_by_overlap(ov, ok, edges=(0.0, 0.5)) == [{"low": 0.0, "high": 0.5, "pairs": 6, "rr": 0.5}]
    with pytest.raises(ValueError, match="overlaps and successes"):
        recall_by_overlap([0.1, 0.2], [1])
    with pytest.raises(ValueError, match="edges expected"):
        recall_by_overlap([0.1], [1], edges=(0.3, 0.2))

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from oaaformer.metrics import (
    info_registration_success,
    info_rmse_squared,
    is_evaluated_pair,
    registration_recall_3dmatch,
)

from ._helpers import make_T, read_blocks, rot_axis

KITCHEN = "3dmatch/benchmarks/3DMatch/7-scenes-redkitchen"


@pytest.fixture(scope="module")
def kitchen_01(request):
    root = request.getfixturevalue("shared_data")
    info = read_blocks(root / KITCHEN / "gt.info", 6)[(0, 1)]
    T_gt = read_blocks(root / KITCHEN / "gt.log", 4)[(0, 1)]
    return T_gt, info


def test_real_info_entry_values(kitchen_01):
    _, S = kitchen_01
    # The values printed in the real file (first entry of redkitchen gt.info).
    assert S[0, 0] == 5000.0 and S[4, 4] == pytest.approx(27101.0840) and S[0, 5] == pytest.approx(1261.95044)


def test_info_rmse_on_real_entry_hand_computed(kitchen_01):
    T_gt, S = kitchen_01
    assert info_rmse_squared(T_gt, T_gt, S) == pytest.approx(0.0, abs=1e-12)
    # Pure translation of 0.1 m: xi = [0.1, 0, 0, 0, 0, 0] -> 0.01 * S00 / S00.
    assert info_rmse_squared(T_gt @ make_T(t=(0.1, 0, 0)), T_gt, S) == pytest.approx(0.01, rel=1e-9)
    # Rotation about y by 10 deg: xi = [0,0,0, 0, sin 5deg, 0] -> sin²(5°) * 27101.0840 / 5000.
    e10 = np.sin(np.radians(5)) ** 2 * 27101.0840 / 5000.0
    assert info_rmse_squared(T_gt @ make_T(rot_axis("y", 10)), T_gt, S) == pytest.approx(e10, rel=1e-6)
    assert e10 > 0.04  # RMSE ≈ 0.203 m: fails the 0.2 m threshold ...
    assert not info_registration_success(T_gt @ make_T(rot_axis("y", 10)), T_gt, S)
    assert info_registration_success(T_gt @ make_T(rot_axis("y", 9)), T_gt, S)  # ... 9 deg passes


@pytest.mark.parametrize("deg", [20.0, -20.0, 340.0])
def test_info_rmse_cross_term_sign_follows_w_nonnegative(kitchen_01, deg):
    T_gt, S = kitchen_01
    # z-rotation plus x-translation: xi = [0.05, 0, 0, 0, 0, s], s = sin(deg/2) with w >= 0.
    s = np.sin(np.radians(deg) / 2.0) * np.sign(np.cos(np.radians(deg) / 2.0))
    t = 0.05
    hand = (t * t * 5000.0 + 2 * t * s * 1261.95044 + s * s * 3569.40430) / 5000.0
    got = info_rmse_squared(T_gt @ make_T(rot_axis("z", deg), (t, 0, 0)), T_gt, S)
    assert got == pytest.approx(hand, rel=1e-6)


def test_info_rmse_approximates_point_rmse(rng):
    # Build Σ = Σ_p JᵀJ with J = [I, -2[p]x] (ElasticReconstruction) and compare with the real
    # mean squared displacement of the points under a small motion ΔT.
    pts = rng.uniform(-1, 1, (2000, 3)) + np.array([0, 0, 2.0])
    S = np.zeros((6, 6))
    for x, y, z in pts:
        J = np.array([[1, 0, 0, 0, 2 * z, -2 * y], [0, 1, 0, -2 * z, 0, 2 * x], [0, 0, 1, 2 * y, -2 * x, 0]])
        S += J.T @ J
    for seed in range(5):
        D = make_T(
            Rotation.from_rotvec(np.random.default_rng(seed).normal(0, 0.02, 3)).as_matrix(),
            np.random.default_rng(seed + 10).normal(0, 0.02, 3),
        )
        true = np.mean(np.sum((pts @ D[:3, :3].T + D[:3, 3] - pts) ** 2, axis=1))
        assert info_rmse_squared(D, np.eye(4), S) == pytest.approx(true, rel=2e-2)


def test_zero_info_counts_as_failure(shared_data):
    path = shared_data / "3dmatch/benchmarks/3DLoMatch/sun3d-home_md-home_md_scan9_2012_sep_30"
    S = read_blocks(path / "gt.info", 6)[(23, 25)]
    T_gt = read_blocks(path / "gt.log", 4)[(23, 25)]
    assert not S.any()  # the known defect of the Predator copy
    assert info_rmse_squared(T_gt, T_gt, S) == float("inf")
    res = registration_recall_3dmatch({("home_md", 23, 25): (T_gt, S)}, {("home_md", 23, 25): T_gt})
    assert res["rr"] == 0.0 and not np.isnan(res["rr"])
    geo = shared_data / "3dmatch/benchmarks_geotransformer_variant/3DLoMatch/sun3d-home_md-home_md_scan9_2012_sep_30"
    S2 = read_blocks(geo / "gt.info", 6)[(23, 25)]
    assert S2[0, 0] == 2.0 and info_registration_success(T_gt, T_gt, S2)


def test_registration_recall_per_scene_mean_and_pair_filter():
    S = np.eye(6) * 10.0
    good = np.eye(4)
    bad = make_T(t=(1.0, 0, 0))
    gt = {
        ("a", 0, 2): (np.eye(4), S),
        ("a", 0, 3): (np.eye(4), S),
        ("a", 1, 5): (np.eye(4), S),
        ("a", 4, 5): (np.eye(4), S),  # consecutive: not evaluated
        ("b", 0, 7): (np.eye(4), S),
    }  # no estimate: failure
    est = {("a", 0, 2): good, ("a", 0, 3): good, ("a", 1, 5): bad, ("a", 4, 5): bad}
    res = registration_recall_3dmatch(gt, est)
    assert res["per_scene"] == {"a": pytest.approx(2 / 3), "b": 0.0}
    assert res["rr"] == pytest.approx(1 / 3)  # per-scene mean, not pooled 2/4
    assert res["num_pairs"] == {"a": 3, "b": 1}
    assert ("a", 4, 5) not in res["success"]
    assert is_evaluated_pair(0, 2) and not is_evaluated_pair(3, 4)


def test_information_matrix_matches_the_loop_construction(rng):
    from oaaformer.metrics import information_matrix, overlap_information_matrix

    pts = rng.normal(size=(50, 3))
    S = np.zeros((6, 6))
    for x, y, z in pts:
        J = np.array([[1, 0, 0, 0, 2 * z, -2 * y], [0, 1, 0, -2 * z, 0, 2 * x], [0, 0, 1, 2 * y, -2 * x, 0]])
        S += J.T @ J
    np.testing.assert_allclose(information_matrix(pts), S, rtol=1e-12)
    # overlap: only source points with a reference point within the radius under T_gt
    T = make_T(rot_axis("z", 30), (1.0, 0, 0))
    src = np.array([[0.0, 0, 0], [1, 0, 0], [5, 5, 5]])
    ref = (src @ T[:3, :3].T + T[:3, 3])[:2] + 0.01
    np.testing.assert_allclose(overlap_information_matrix(src, ref, T, 0.05), information_matrix(src[:2]))
    assert not overlap_information_matrix(src, ref, T, 0.001).any()

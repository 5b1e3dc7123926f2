import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from oaaformer.metrics import (
    isotropic_errors,
    mat2quat,
    relative_rotation_error,
    relative_translation_error,
    transform_errors,
)

from ._helpers import make_T, rot_axis


def test_mat2quat_hand_values():
    c = np.cos(np.radians(45))
    np.testing.assert_allclose(mat2quat(np.eye(3)), [1, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(mat2quat(rot_axis("z", 90)), [c, 0, 0, c], atol=1e-12)
    # 270 deg about z is -90 deg: w >= 0 forces a negative z component.
    np.testing.assert_allclose(mat2quat(rot_axis("z", 270)), [c, 0, 0, -c], atol=1e-12)
    np.testing.assert_allclose(mat2quat(rot_axis("x", -60)), [np.cos(np.radians(30)), -0.5, 0, 0], atol=1e-12)


def test_mat2quat_matches_scipy_with_w_nonnegative(rng):
    for R in Rotation.random(50, random_state=1).as_matrix():
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        ref = np.array([w, x, y, z]) * (1 if w >= 0 else -1)
        q = mat2quat(R)
        assert q[0] >= 0
        np.testing.assert_allclose(q, ref, atol=1e-10)


def test_mat2quat_rejects_bad_shape():
    with pytest.raises(ValueError, match="mat2quat: R expected shape"):
        mat2quat(np.eye(4))


def test_rre_rte_hand_values():
    assert relative_rotation_error(rot_axis("y", 30), np.eye(3)) == pytest.approx(30.0, abs=1e-9)
    R = Rotation.random(random_state=3).as_matrix()
    assert relative_rotation_error(R @ rot_axis("x", 170), R) == pytest.approx(170.0, abs=1e-7)
    assert relative_translation_error([1, 2, 3], [1, 2, 5]) == pytest.approx(2.0)
    rre, rte = transform_errors(make_T(rot_axis("z", 5), (3, 4, 0)), np.eye(4))
    assert rre == pytest.approx(5.0, abs=1e-9) and rte == pytest.approx(5.0)
    # Identical rotation: arccos argument clipped, no NaN.
    assert relative_rotation_error(R, R) == pytest.approx(0.0, abs=1e-5)


def test_isotropic_errors_of_a_known_residual():
    T_gt = make_T(Rotation.random(random_state=5).as_matrix(), (0.3, -0.2, 0.1))
    D = make_T(rot_axis("z", 3.0), (0.03, 0.04, 0.0))
    rre, rte = isotropic_errors(T_gt @ D, T_gt)
    assert rre == pytest.approx(3.0, abs=1e-8)
    assert rte == pytest.approx(0.05, abs=1e-12)

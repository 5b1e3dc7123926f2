"""support_margin: the estimated pose's inliers against the best competing pose's, checked
against brute-force counts on correspondences built from two known poses."""

import numpy as np
import pytest

from oaaformer.registration import fsr
from oaaformer.registration.confidence import residuals, support_margin


def _rigid(rng, angle_deg, shift):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = np.deg2rad(angle_deg)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K
    T[:3, 3] = shift
    return T


def _two_pose_corr(rng, n1, n2, n_out, noise=0.01):
    """Correspondences: n1 consistent with T1, n2 with T2, n_out random; in a 3 m cube."""
    T1, T2 = _rigid(rng, 30, [0.5, 0.2, -0.3]), _rigid(rng, 120, [-1.0, 0.8, 0.4])
    src = rng.uniform(-1.5, 1.5, size=(n1 + n2 + n_out, 3))
    ref = rng.uniform(-1.5, 1.5, size=src.shape)
    for T, sl in ((T1, slice(0, n1)), (T2, slice(n1, n1 + n2))):
        ref[sl] = src[sl] @ T[:3, :3].T + T[:3, 3] + rng.normal(scale=noise, size=(sl.stop - sl.start, 3))
    return src, ref, T1, T2


def _fsr_solver(src, ref):
    def solve(keep):
        res = fsr(src[keep], ref[keep], acceptance_radius=0.1)
        return res.transform if res.success else None

    return solve


def test_margin_counts_the_second_pose_by_brute_force():
    rng = np.random.default_rng(0)
    src, ref, T1, T2 = _two_pose_corr(rng, 300, 100, 200)
    sm = support_margin(src, ref, T1, _fsr_solver(src, ref), radius=0.1)
    r1, r2 = residuals(src, ref, T1), residuals(src, ref, T2)
    assert sm.num_inliers == int((r1 < 0.1).sum())
    # FSR finds T2 among the rest: its inliers are those of T2 that are not within 0.2 of T1
    want = int(((r2 < 0.1) & (r1 >= 0.2)).sum())
    assert abs(sm.num_competing - want) <= 3, (sm.num_competing, want)
    assert 95 <= want <= 100
    assert sm.margin == pytest.approx(sm.num_inliers / sm.num_competing)
    assert 2.8 < sm.margin < 3.3


def test_a_tie_gives_margin_near_one_from_either_side():
    rng = np.random.default_rng(1)
    src, ref, T1, T2 = _two_pose_corr(rng, 150, 150, 100)
    for T in (T1, T2):
        sm = support_margin(src, ref, T, _fsr_solver(src, ref), radius=0.1)
        assert 0.9 < sm.margin < 1.1, sm


def test_the_near_tail_is_excluded_from_the_competing_estimate():
    rng = np.random.default_rng(2)
    src = rng.uniform(-1, 1, size=(400, 3))
    T = _rigid(rng, 10, [0.1, 0, 0])
    ref = src @ T[:3, :3].T + T[:3, 3]
    # 100 exact inliers, 100 at residual 0.15 (the tail), 200 at residual 0.5
    offsets = np.concatenate([np.zeros(100), np.full(100, 0.15), np.full(200, 0.5)])
    direction = rng.normal(size=(400, 3))
    ref += direction / np.linalg.norm(direction, axis=1, keepdims=True) * offsets[:, None]
    seen = {}

    def solve(keep):
        seen["keep"] = keep.copy()
        return T  # re-electing the pose itself: it may only count what lies beyond the exclusion

    sm = support_margin(src, ref, T, solve, radius=0.1, exclusion=2.0)
    np.testing.assert_array_equal(seen["keep"], offsets >= 0.2)
    assert (sm.num_inliers, sm.num_competing, sm.margin) == (100, 0, 100.0)
    sm = support_margin(src, ref, T, solve, radius=0.1, exclusion=1.0)
    np.testing.assert_array_equal(seen["keep"], offsets >= 0.1)
    assert sm.num_competing == 0  # the tail is outside the radius of T too


def test_no_competing_pose():
    src = np.random.default_rng(3).uniform(size=(50, 3))
    called = []
    sm = support_margin(src, src, np.eye(4), lambda keep: called.append(1), radius=0.1)
    assert called == [] and (sm.num_inliers, sm.num_competing, sm.margin) == (50, 0, 50.0)  # < 3 left
    ref = src.copy()
    ref[:10] += 1.0
    sm = support_margin(src, ref, np.eye(4), lambda keep: None, radius=0.1)  # the solver found none
    assert (sm.num_inliers, sm.num_competing, sm.margin) == (40, 0, 40.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(src=np.zeros((5, 2))), "src and ref must both be"),
        (dict(ref=np.zeros((4, 3))), "src and ref must both be"),
        (dict(transform=np.eye(3)), "transform must be"),
        (dict(radius=0.0), "radius must be > 0"),
        (dict(exclusion=0.5), "exclusion must be >= 1"),
    ],
)
def test_bad_arguments_are_named(kwargs, match):
    args = dict(
        src=np.zeros((5, 3)), ref=np.zeros((5, 3)), transform=np.eye(4), solve=lambda k: None, radius=0.1, exclusion=2.0
    )
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        support_margin(**args)

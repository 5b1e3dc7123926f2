"""Open3D RANSAC wrapper sanity: recovery, seeding, checkers, failure and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from oaaformer.registration import ransac

from ._cases import rmse, synthetic

pytestmark = pytest.mark.open3d


def test_recovers_and_reports(rng):
    src, ref, _, _, _, T, inl = synthetic(rng, 400, 0.5, noise=0.005)
    for checkers in (False, True):
        res = ransac(src, ref, 0.05, max_iterations=20000, seed=3, checkers=checkers)
        assert res.success and res.method == "ransac" and res.status == 0
        assert rmse(res.transform, T, src) < 0.02
        mask = np.linalg.norm(src @ res.rotation.T + res.translation - ref, axis=1) < 0.05
        assert np.array_equal(res.inlier_mask, mask) and res.num_inliers == mask.sum()
        assert res.inlier_mask[inl].mean() > 0.95 and res.num_hypotheses == 20000


def test_too_few_correspondences_fail_cleanly():
    p = np.random.default_rng(0).uniform(size=(2, 3))
    res = ransac(p, p, 0.05)
    assert not res.success and res.status == 2 and np.array_equal(res.transform, np.eye(4))


def _rot_z(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("case", ["collinear", "coincident"])
def test_degenerate_inputs_fail_as_fsr_does(case):
    """Collinear or coincident correspondences leave the rotation undetermined: RANSAC once
    reported success with poses 65-74 deg off; now status 2, like FSR."""
    from oaaformer.registration import fsr

    if case == "collinear":
        src = np.outer(np.linspace(0, 2, 60), [1.0, 0.5, -0.2])
    else:
        src = np.ones((60, 3))
    ref = src @ _rot_z(70).T + 1.0
    res = ransac(src, ref, 0.05, max_iterations=2000, seed=0)
    assert not res.success and res.status == 2 and np.array_equal(res.transform, np.eye(4))
    assert res.num_inliers == 0 and not res.inlier_mask.any() and "degenerate" in res.message
    assert fsr(src, ref, acceptance_radius=0.05).status == 2  # the same verdict


def test_collinear_consensus_among_outliers_fails(rng):
    """A well-spread set whose best consensus is a line: the pose about it is arbitrary."""
    line = np.outer(np.linspace(0, 2, 80), [1.0, 0.5, -0.2])
    src = np.vstack([line, rng.uniform(-3, 3, (20, 3))])
    ref = np.vstack([line @ _rot_z(70).T + 1.0, rng.uniform(-3, 3, (20, 3))])
    res = ransac(src, ref, 0.05, max_iterations=500, seed=0)
    assert not res.success and res.status == 2 and "degenerate consensus" in res.message


def test_bad_input():
    p = np.zeros((10, 3))
    with pytest.raises(ValueError, match="ransac: ref_corr"):
        ransac(p, np.zeros((9, 3)), 0.05)
    with pytest.raises(ValueError, match="ransac: inlier_threshold"):
        ransac(p, p, 0.0)
    with pytest.raises(ValueError, match="ransac: confidence"):
        ransac(p, p, 0.05, confidence=1.5)
    bad = p.copy()
    bad[1, 2] = np.inf
    with pytest.raises(ValueError, match="ransac: src_corr must have finite"):
        ransac(bad, p, 0.05)


_LONG_RANSAC = """
import sys, numpy as np
from oaaformer.registration import ransac
rng = np.random.default_rng(0)
a, b = rng.normal(size=(4000, 3)), rng.normal(size=(4000, 3))
print("started", flush=True)
try:
    ransac(a, b, 0.05, max_iterations=10**8, confidence=1.0)   # hours without an interrupt
except KeyboardInterrupt:
    print("interrupted", flush=True)
    sys.exit(130)
print("finished", flush=True)
"""


def test_ctrl_c_stops_a_long_ransac_at_once(interruptible_popen):
    # Open3D's RANSAC loop never checks for signals; the wrapper must still honour SIGINT.
    import signal
    import subprocess
    import sys
    import time

    proc = interruptible_popen(
        [sys.executable, "-c", _LONG_RANSAC], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "started"
        time.sleep(2.0)  # well inside the RANSAC call
        assert proc.poll() is None, proc.stderr.read()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert out.strip() == "interrupted"

"""fpfh_correspondences on the real fragment pair: mutual NN checked by brute force, and the
correspondences carry enough true matches for FSR to register the pair."""

from __future__ import annotations

import numpy as np
import pytest

from oaaformer.registration import fpfh_correspondences, fpfh_features, fsr

from ._cases import apply, load_pair, rmse

pytestmark = pytest.mark.open3d


def test_fpfh_correspondences_real_pair(shared_data):
    src_pts, ref_pts, T = load_pair(shared_data)
    v = 0.05
    src_c, ref_c, sf, rf = fpfh_correspondences(src_pts, ref_pts, v)
    K = len(src_c)
    assert K > 100 and src_c.shape == ref_c.shape == (K, 3)
    assert sf.shape == rf.shape == (K, 33) and sf.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(sf, axis=1), 1.0, atol=1e-5)
    # brute force in float64: every returned pair is a mutual nearest neighbour in feature
    # space (compared by distance, so exact ties cannot make the check flaky), and no mutual
    # pair is missing
    sp, sfa = fpfh_features(src_pts, v)
    rp, rfa = fpfh_features(ref_pts, v)
    a, b = sfa.astype(np.float64), rfa.astype(np.float64)
    d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    si = np.array([np.flatnonzero((sp == x).all(1))[0] for x in src_c])
    ri = np.array([np.flatnonzero((rp == x).all(1))[0] for x in ref_c])
    np.testing.assert_allclose(d[si, ri], d[si].min(1), atol=1e-9)
    np.testing.assert_allclose(d[si, ri], d[:, ri].min(0), atol=1e-9)
    s2r, r2s = d.argmin(1), d.argmin(0)
    assert abs(K - int((r2s[s2r] == np.arange(len(sp))).sum())) <= 2
    # real content: a few percent of them are true matches, and FSR registers the pair
    inlier_ratio = (np.linalg.norm(apply(T, src_c) - ref_c, axis=1) < 0.1).mean()
    assert inlier_ratio > 0.03
    res = fsr(src_c, ref_c, None, sf, rf)
    assert res.success and rmse(res.transform, T, src_pts) < 0.2

"""Augmentations keep the ground truth consistent (exact correspondences, float64 references)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from oaaformer.data import augmentation as A


def _pair(rng, n=500):
    src = rng.uniform(-2, 2, (n, 3)).astype(np.float32)
    T = A.rigid(Rotation.random(random_state=1).as_matrix(), rng.normal(size=3))
    ref = (src.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    return ref, src, T


def _residual(ref, src, T):
    return np.abs(src.astype(np.float64) @ T[:3, :3].T + T[:3, 3] - ref).max()


def test_euler_zyx_matches_scipy():
    rng = np.random.default_rng(0)
    for _ in range(5):
        ang = rng.uniform(0, 2 * np.pi, 3)
        np.testing.assert_allclose(A.euler_zyx_rotation(ang), Rotation.from_euler("zyx", ang).as_matrix(), atol=1e-12)


def test_haar_rotation_is_uniform():
    rng = np.random.default_rng(0)
    Rs = np.stack([A.haar_rotation(rng) for _ in range(4000)])
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", Rs, Rs), np.broadcast_to(np.eye(3), Rs.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(Rs), 1.0, atol=1e-12)
    # Haar measure: E[R] = 0 and the rotation angle has density (1 - cos t) / pi on [0, pi]
    assert np.abs(Rs.mean(0)).max() < 0.05
    angles = np.arccos(np.clip((np.trace(Rs, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert np.mean(angles) == pytest.approx(np.pi / 2 + 2 / np.pi, abs=0.03)  # E[t] = pi/2 + 2/pi


@pytest.mark.parametrize("seed", range(4))
def test_augment_3dmatch_consistent(seed):
    rng = np.random.default_rng(seed)
    ref, src, T = _pair(rng)
    r2, s2, T2 = A.augment_3dmatch(ref, src, T, np.random.default_rng(seed), noise=0.0)
    assert _residual(r2, s2, T2) < 1e-5 and not np.allclose(T2, T)
    moved_ref, moved_src = not np.allclose(r2, ref), not np.allclose(s2, src)
    assert moved_ref != moved_src  # exactly one cloud is rotated
    r3, s3, T3 = A.augment_3dmatch(ref, src, T, np.random.default_rng(seed), noise=0.005)
    np.testing.assert_array_equal(T3, T2)
    assert np.abs(r3 - r2).max() <= 0.0025 + 1e-6 and np.abs(s3 - s2).max() <= 0.0025 + 1e-6
    assert np.abs(r3 - r2).max() > 0.002


@pytest.mark.parametrize("seed", range(4))
def test_augment_kitti_consistent(seed):
    rng = np.random.default_rng(seed)
    ref, src, T = _pair(rng)
    r2, s2, T2 = A.augment_kitti(ref, src, T, np.random.default_rng(seed), noise=0.0, scale=(0.8, 1.2), shift=2.0)
    assert _residual(r2, s2, T2) < 1e-4
    np.testing.assert_allclose(T2[:3, :3] @ T2[:3, :3].T, np.eye(3), atol=1e-12)  # scale folds into points
    s = np.linalg.norm(r2[1] - r2[0]) / np.linalg.norm(ref[1] - ref[0])
    assert 0.8 <= s <= 1.2
    # both clouds shifted independently within [-2, 2]^3 (centroids move differently)
    r_plain, s_plain, _ = A.augment_kitti(
        ref, src, T, np.random.default_rng(seed), noise=0.0, scale=(0.8, 1.2), shift=0.0
    )
    d_ref, d_src = (r2 - r_plain).mean(0), (s2 - s_plain).mean(0)
    assert np.abs(d_ref).max() <= 2 and np.abs(d_src).max() <= 2 and not np.allclose(d_ref, d_src)


def test_transform_rotated_pair():
    rng = np.random.default_rng(5)
    ref, src, T = _pair(rng)
    Aq, Ap = A.haar_rotation(rng), A.haar_rotation(rng)
    T2 = A.transform_rotated_pair(T, Aq, Ap)
    assert _residual((ref @ Aq.T).astype(np.float32), (src @ Ap.T).astype(np.float32), T2) < 1e-5


def test_random_subset_and_item_rng():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(100, 3))
    sub = A.random_subset(pts, 30, rng)
    assert sub.shape == (30, 3) and len({tuple(p) for p in sub}) == 30
    assert {tuple(p) for p in sub} <= {tuple(p) for p in pts}
    assert A.random_subset(pts, 200, rng) is pts and A.random_subset(pts, None, rng) is pts
    assert A.item_rng(0, 3).random() != A.item_rng(0, 3).random()  # a new stream per call


def test_modelnet_crop_and_resample():
    rs = np.random.RandomState(0)
    pts = np.random.default_rng(0).normal(size=(2048, 3)).astype(np.float32)
    m7 = A.modelnet_crop(pts, 0.7, rs)
    assert abs(m7.sum() - 0.7 * 2048) <= 1
    m5 = A.modelnet_crop(pts, 0.5, np.random.RandomState(1))
    d = A.uniform_2_sphere(np.random.RandomState(1))
    np.testing.assert_array_equal(m5, (pts - pts.mean(0)) @ d > 0)  # p_keep 0.5: the centroid plane
    idx = A.modelnet_resample(pts[:100], 150, np.random.RandomState(0))
    assert len(idx) == 150 and set(idx.tolist()) == set(range(100))
    idx = A.modelnet_resample(pts, 717, np.random.RandomState(0))
    assert len(set(idx.tolist())) == 717
    g = A.modelnet_euler_transform(np.random.RandomState(0))
    assert g.dtype == np.float32 and g.shape == (3, 4) and np.abs(g[:, 3]).max() <= 0.5

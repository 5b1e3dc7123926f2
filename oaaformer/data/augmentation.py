"""Training augmentations and random rotations of GeoTransformer's protocols, numpy, explicit generators.

Every function takes its random generator explicitly (``np.random.Generator``, or a legacy
``np.random.RandomState`` for the ModelNet protocol, which must reproduce the reference's legacy
stream). Transforms follow the package convention: ``T (4,4)`` maps src onto ref,
``ref ~= src @ R.T + t``; every function that moves a cloud returns the updated ``T``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "item_rng",
    "haar_rotation",
    "euler_zyx_rotation",
    "random_euler_rotation",
    "rigid",
    "apply_rigid",
    "random_subset",
    "augment_3dmatch",
    "augment_kitti",
    "uniform_2_sphere",
    "modelnet_crop",
    "modelnet_euler_transform",
    "modelnet_resample",
    "modelnet_jitter",
    "transform_rotated_pair",
]

_counter = 0


def item_rng(seed: int, index: int, epoch: int | None = None) -> np.random.Generator:
    """A fresh generator for one training item.

    With ``epoch`` (set by the trainer through the datasets' ``set_epoch``) it depends only on
    ``(seed, epoch, index)``: fresh augmentation every epoch, independent of workers, and exactly
    reproducible when a run is resumed. Without it: distinct per process/DataLoader worker (the
    worker's torch seed), per item and per call; outside workers (seed, index, call count)."""
    if epoch is not None:
        return np.random.default_rng([int(seed) % (2**63), int(epoch), int(index)])
    global _counter
    _counter += 1
    worker_seed = 0
    try:
        import torch.utils.data

        info = torch.utils.data.get_worker_info()
        if info is not None:
            worker_seed = int(info.seed) % (2**63)
    except ImportError:  # pragma: no cover
        pass
    return np.random.default_rng([int(seed) % (2**63), worker_seed, int(index), _counter])


def rigid(R: np.ndarray, t: np.ndarray | None = None) -> np.ndarray:
    """``(4,4) float64`` from ``R (3,3)`` and ``t (3,)``."""
    T = np.eye(4)
    T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, np.float64).reshape(3)
    return T


def apply_rigid(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``points (N,3) @ R.T + t``, computed in float64 and returned in the input dtype."""
    p = np.asarray(points, np.float64) @ T[:3, :3].T + T[:3, 3]
    return p.astype(points.dtype, copy=False)


def haar_rotation(rng) -> np.ndarray:
    """A Haar-uniform random rotation ``(3,3) float64`` (unit quaternion from 4 Gaussians)."""
    q = rng.normal(size=4)
    n = np.linalg.norm(q)
    while n < 1e-12:  # pragma: no cover - probability zero
        q = rng.normal(size=4)
        n = np.linalg.norm(q)
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def euler_zyx_rotation(angles: Sequence[float]) -> np.ndarray:
    """``scipy Rotation.from_euler('zyx', angles)`` (extrinsic z, then y, then x):
    ``Rx(angles[2]) @ Ry(angles[1]) @ Rz(angles[0])``, as GeoTr's ``random_sample_rotation``."""
    a, b, c = (float(x) for x in angles)
    return _rx(c) @ _ry(b) @ _rz(a)


def random_euler_rotation(rng, rotation_factor: float = 1.0) -> np.ndarray:
    """GeoTr's ``random_sample_rotation``: ZYX Euler angles each from U[0, 2 pi / factor)."""
    return euler_zyx_rotation(rng.random(3) * 2.0 * np.pi / rotation_factor)


def random_subset(points: np.ndarray, limit: int | None, rng) -> np.ndarray:
    """A random subset of ``limit`` points when the cloud is larger (order permuted), else as is."""
    if limit is None or len(points) <= limit:
        return points
    return points[rng.permutation(len(points))[:limit]]


def _rotate_one(ref, src, T, rng, rotation_factor):
    """Rotate ref (p = 0.5) or src by a random ZYX rotation A, keeping T consistent (GeoTr order:
    the rotation is drawn first, then the coin)."""
    A = random_euler_rotation(rng, rotation_factor)
    R, t = T[:3, :3], T[:3, 3]
    if rng.random() > 0.5:
        ref = (ref.astype(np.float64) @ A.T).astype(np.float32)
        R, t = A @ R, A @ t
    else:
        src = (src.astype(np.float64) @ A.T).astype(np.float32)
        R = R @ A.T
    return ref, src, rigid(R, t)


def augment_3dmatch(
    ref: np.ndarray,
    src: np.ndarray,
    T: np.ndarray,
    rng,
    noise: float = 0.005,
    rotation: bool = True,
    rotation_factor: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """3DMatch training augmentation (GeoTr's): a random ZYX rotation of ref (p = 0.5)
    or src, then uniform noise ``(U[0,1) - 0.5) * noise`` on every coordinate of both clouds.

    Args: ``ref (M,3)``, ``src (N,3)`` float32, ``T (4,4)`` src -> ref. Returns the new triple."""
    T = np.asarray(T, np.float64)
    if rotation:
        ref, src, T = _rotate_one(ref, src, T, rng, rotation_factor)
    ref = (ref + (rng.random((len(ref), 3)) - 0.5) * noise).astype(np.float32)
    src = (src + (rng.random((len(src), 3)) - 0.5) * noise).astype(np.float32)
    return ref, src, T


def augment_kitti(
    ref: np.ndarray,
    src: np.ndarray,
    T: np.ndarray,
    rng,
    noise: float = 0.01,
    rotation: bool = True,
    rotation_factor: float = 1.0,
    scale: Sequence[float] | None = (0.8, 1.2),
    shift: float = 2.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """KITTI training augmentation (GeoTr's, in its order): noise ``(U - 0.5) * noise``; a
    random ZYX rotation of one cloud (p = 0.5); a common scale from U[scale]; independent shifts
    U[-shift, shift]^3 per cloud. ``T`` is updated throughout (src -> ref)."""
    T = np.asarray(T, np.float64)
    ref = (ref + (rng.random((len(ref), 3)) - 0.5) * noise).astype(np.float32)
    src = (src + (rng.random((len(src), 3)) - 0.5) * noise).astype(np.float32)
    if rotation:
        ref, src, T = _rotate_one(ref, src, T, rng, rotation_factor)
    R, t = T[:3, :3].copy(), T[:3, 3].copy()
    if scale is not None:
        s = scale[0] + (scale[1] - scale[0]) * rng.random()
        ref = (ref * s).astype(np.float32)
        src = (src * s).astype(np.float32)
        t = t * s
    if shift:
        ref_shift = rng.uniform(-shift, shift, 3)
        src_shift = rng.uniform(-shift, shift, 3)
        ref = (ref + ref_shift).astype(np.float32)
        src = (src + src_shift).astype(np.float32)
        t = t + ref_shift - R @ src_shift  # ref + rs = R (src + ss - ss) + t + rs
    return ref, src, rigid(R, t)


def transform_rotated_pair(T: np.ndarray, ref_rotation: np.ndarray, src_rotation: np.ndarray) -> np.ndarray:
    """Ground truth after ``ref <- A_Q ref``, ``src <- A_P src``: ``A_Q T A_P^T``."""
    return rigid(ref_rotation) @ np.asarray(T, np.float64) @ rigid(src_rotation).T


# ---------------------------------------------------------------------------------------------
# ModelNet (RPM-Net protocol as used by Predator/RegTR). ``rs`` is a legacy
# np.random.RandomState so that the reference's stream is reproduced draw for draw.


def uniform_2_sphere(rs) -> np.ndarray:
    """A direction uniform on S^2: ``phi ~ U[0, 2 pi)`` then ``cos(theta) ~ U[-1, 1]``."""
    phi = rs.uniform(0.0, 2 * np.pi)
    cos_theta = rs.uniform(-1.0, 1.0)
    theta = np.arccos(cos_theta)
    return np.stack((np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)), axis=-1)


def modelnet_crop(points: np.ndarray, p_keep: float, rs) -> np.ndarray:
    """Boolean keep-mask ``(N,)``: points on the positive side of a random plane through the
    centroid, shifted so that ~p_keep of them remain (threshold 0 when p_keep == 0.5)."""
    p_keep = np.float32(p_keep)  # the reference stores p_keep as float32
    direction = uniform_2_sphere(rs)
    centered = points[:, :3] - np.mean(points[:, :3], axis=0)
    dist = np.dot(centered, direction)
    if p_keep == 0.5:
        return dist > 0
    return dist > np.percentile(dist, (1.0 - p_keep) * 100)


def modelnet_euler_transform(rs, rot_mag: float = 45.0, trans_mag: float = 0.5) -> np.ndarray:
    """The source perturbation ``(3,4) float32 [R | t]``: ``R = Rx Ry Rz`` with angles
    ``uniform() * pi * rot_mag / 180`` (x, y, z in that order), then ``t ~ U[-trans_mag, trans_mag]^3``."""
    ax = rs.uniform() * np.pi * rot_mag / 180.0
    ay = rs.uniform() * np.pi * rot_mag / 180.0
    az = rs.uniform() * np.pi * rot_mag / 180.0
    R = _rx(ax) @ _ry(ay) @ _rz(az)
    t = rs.uniform(-trans_mag, trans_mag, 3)
    return np.concatenate((R, t[:, None]), axis=1).astype(np.float32)


def modelnet_resample(points: np.ndarray, k: int, rs) -> np.ndarray:
    """Indices of k points: without replacement when the cloud has >= k points, else every point
    once (random order) plus random repeats (RPM-Net's ``Resampler``)."""
    n = len(points)
    if k <= n:
        return rs.choice(n, k, replace=False)
    return np.concatenate([rs.choice(n, n, replace=False), rs.choice(n, k - n, replace=True)])


def modelnet_jitter(points: np.ndarray, rs, scale: float = 0.01, clip: float = 0.05) -> np.ndarray:
    """``points + clip(N(0, scale), -clip, clip)`` per coordinate (dtype kept)."""
    noise = np.clip(rs.normal(0.0, scale=scale, size=(len(points), 3)), a_min=-clip, a_max=clip)
    out = points.copy()
    out[:, :3] += noise
    return out

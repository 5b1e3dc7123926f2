"""Small numpy geometry helpers shared by the synthetic generators (no Open3D, no torch).

Everything takes an explicit ``np.random.Generator`` so that outputs depend only on its seed.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Haar-uniform rotation (unit quaternion from a 4-D Gaussian). Returns ``(3, 3) float64``."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return quat_to_matrix(q)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` -> ``(3, 3) float64`` rotation matrix."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def axis_angle_to_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' formula; ``axis (3,)`` need not be normalised. Returns ``(3, 3) float64``."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """``(4, 4) float64`` from ``R (3, 3)`` and ``t (3,)``."""
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = translation
    return t


def invert_transform(transform: np.ndarray) -> np.ndarray:
    """Inverse of a rigid ``(4, 4)`` transform, ``[R^T | -R^T t]``."""
    r = transform[:3, :3]
    return make_transform(r.T, -r.T @ transform[:3, 3])


def apply_transform(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """``points (N, 3)`` -> ``points @ R.T + t`` in float64 ``(N, 3)``."""
    p = np.asarray(points, dtype=np.float64)
    return p @ transform[:3, :3].T + transform[:3, 3]


def voxel_barycentres(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Grid subsampling like ``oaaformer.ops.grid_subsample``: one point per occupied
    voxel of the grid aligned to multiples of ``voxel_size``, equal to the barycentre of its points
    (accumulated in float64). Output order is by sorted voxel key (deterministic).

    ``points (N, 3)`` float -> ``(M, 3) float64``.
    """
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0:
        return np.zeros((0, 3))
    keys = np.floor(p / voxel_size).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    # Linear key is safe: fragments span at most a few hundred voxels per axis.
    lin = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inverse, counts = np.unique(lin, return_inverse=True, return_counts=True)
    out = np.zeros((len(counts), 3))
    for k in range(3):
        out[:, k] = np.bincount(inverse, weights=p[:, k], minlength=len(counts))
    return out / counts[:, None]


def overlap_ratio(
    src: np.ndarray, ref: np.ndarray, transform: np.ndarray, radius: float, ref_tree: cKDTree | None = None
) -> float:
    """Fraction of the points of the *smaller* cloud that have a neighbour in the other within
    ``radius`` once ``src (N, 3)`` is mapped by ``transform`` onto ``ref (M, 3)``. ``ref_tree``: a
    ``cKDTree`` of ``ref`` to reuse."""
    s = apply_transform(src, transform)
    r = np.asarray(ref, dtype=np.float64)
    if len(s) == 0 or len(r) == 0:
        return 0.0
    if len(s) <= len(r):
        tree = ref_tree if ref_tree is not None else cKDTree(r)
        dist, _ = tree.query(s, k=1, distance_upper_bound=radius)
    else:
        dist, _ = cKDTree(s).query(r, k=1, distance_upper_bound=radius)
    return float(np.mean(dist < radius))

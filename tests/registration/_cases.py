"""Correspondence problems for the estimator tests: synthetic scenes and the real fragment."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

PAIR = "3dmatch/pairs/regtr_redkitchen_0_5"  # cloud_bin_5 = source, cloud_bin_0 = target


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def random_transform(rng: np.random.Generator, max_t: float = 2.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = rng.uniform(-max_t, max_t, 3)
    return T


def apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def synthetic(rng, n: int, inlier_ratio: float, noise: float = 0.0, extent: float = 3.0, dim: int = 16):
    """Scene-scale correspondences: the first round(ratio*n) are inliers (ref = T src + noise),
    the rest random reference points. Scores: inliers U(0.3, 1), outliers U(0, 0.7); features:
    inlier endpoints similar. Returns (src, ref, scores, fs, fr, T, is_inlier)."""
    ni = int(round(inlier_ratio * n))
    T = random_transform(rng)
    src = rng.uniform(0, extent, (n, 3))
    ref = apply(T, src)
    ref[:ni] += rng.normal(0, noise, (ni, 3)) if noise > 0 else 0.0
    ref[ni:] = rng.uniform(0, extent, (n - ni, 3)) + T[:3, 3]
    inl = np.arange(n) < ni
    scores = np.where(inl, rng.uniform(0.3, 1.0, n), rng.uniform(0.0, 0.7, n))
    fs = rng.normal(size=(n, dim)).astype(np.float32)
    fr = np.where(inl[:, None], fs + 0.2 * rng.normal(size=(n, dim)), rng.normal(size=(n, dim))).astype(np.float32)
    return src, ref, scores, fs, fr, T, inl


def load_pair(root: Path):
    """(src_points, ref_points, T_src_to_ref) of the real fragment pair, float64."""
    import torch

    d = Path(root) / PAIR
    src = np.asarray(torch.load(d / "cloud_bin_5.pth", weights_only=False), np.float64)
    ref = np.asarray(torch.load(d / "cloud_bin_0.pth", weights_only=False), np.float64)
    T = np.asarray(json.loads((d / "gt.json").read_text())["T_source_to_target"], np.float64)
    return src, ref, T


def fragment_correspondences(rng, src_pts, ref_pts, T, n: int, inlier_ratio: float, noise: float = 0.01):
    """The benchmark's protocol: inliers = true matches + Gaussian noise, outliers = (random
    source point, random target point). Returns (src, ref, is_inlier)."""
    ni = int(round(inlier_ratio * n))
    idx = rng.choice(len(src_pts), n, replace=False)
    src = src_pts[idx]
    ref = apply(T, src)
    ref[:ni] += rng.normal(0, noise, (ni, 3))
    ref[ni:] = ref_pts[rng.choice(len(ref_pts), n - ni)]
    return src, ref, np.arange(n) < ni


def rmse(T_est, T_gt, points) -> float:
    """RMSE of the estimate against the ground truth over ``points``."""
    return float(np.sqrt(((apply(T_est, points) - apply(T_gt, points)) ** 2).sum(1).mean()))

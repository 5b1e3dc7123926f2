"""Input generators shared by the ops tests (random and adversarial packed batches)."""

from __future__ import annotations

import numpy as np


def random_batch(rng: np.random.Generator, sizes, scale: float = 1.0, offset: float = 0.0):
    """Packed ``(N, 3)`` float32 uniform points in ``offset + [0, scale)^3`` and ``(B,)`` lengths."""
    lengths = np.asarray(sizes, dtype=np.int64)
    pts = (offset + scale * rng.random((int(lengths.sum()), 3))).astype(np.float32)
    return pts, lengths


def lattice_batch(rng: np.random.Generator, sizes, step: float = 0.25, extent: int = 6):
    """Points on a coarse lattice (many exact duplicates and equal distances), shuffled."""
    lengths = np.asarray(sizes, dtype=np.int64)
    pts = (rng.integers(-extent, extent, (int(lengths.sum()), 3)) * step).astype(np.float32)
    return pts, lengths


def adversarial_batches(rng: np.random.Generator):
    """(name, points, lengths) covering the degenerate cases: duplicates, one voxel,
    negative and huge coordinates, empty clouds and inputs, a single point."""
    cases = []
    p, l = lattice_batch(rng, [50, 40])
    cases.append(("duplicates", np.concatenate([p, p[:30]]), np.array([50, 40 + 30])))
    cases.append(("one_voxel", (0.3 + 0.01 * rng.random((25, 3))).astype(np.float32), np.array([25])))
    p, l = random_batch(rng, [60, 70], scale=3.0, offset=-5.0)
    cases.append(("negative", p, l))
    p, l = random_batch(rng, [80, 50], scale=2.0, offset=1e4)
    cases.append(("huge_1e4", p, l))
    p, l = random_batch(rng, [40, 0, 30, 0])
    cases.append(("empty_cloud", p, l))
    cases.append(("single_point", np.array([[0.1, -0.2, 0.3]], np.float32), np.array([1])))
    cases.append(("empty_input", np.zeros((0, 3), np.float32), np.array([0, 0])))
    cases.append(("no_clouds", np.zeros((0, 3), np.float32), np.zeros(0, np.int64)))
    return cases

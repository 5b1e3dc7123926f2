"""Independent helpers for the metric tests (plain numpy, float64)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def rot_axis(axis: str, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def make_T(R=None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def read_blocks(path: Path, rows: int) -> dict:
    """Parse gt.log (rows=4) / gt.info (rows=6): ``{(id0, id1): matrix}``."""
    lines = [ln for ln in Path(path).read_text().splitlines() if ln.strip()]
    out = {}
    for k in range(0, len(lines), rows + 1):
        id0, id1 = (int(v) for v in lines[k].split()[:2])
        out[(id0, id1)] = np.array([[float(v) for v in lines[k + 1 + r].split()] for r in range(rows)])
    return out

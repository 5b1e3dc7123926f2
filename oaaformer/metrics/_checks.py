"""Input validation shared by the metric functions (float64 numpy views of arrays or tensors)."""

from __future__ import annotations

from typing import Any

import numpy as np


def _check_shape(arr: np.ndarray, func: str, arg: str, shape: tuple) -> None:
    """ValueError unless ``arr`` has ``shape`` (``None`` entries match any size; ``()`` = any)."""
    if shape:
        ok = arr.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, arr.shape))
        if not ok:
            want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
            raise ValueError(f"{func}: {arg} expected shape {want}, got {tuple(arr.shape)}")


def as_f64(x: Any, func: str, arg: str, shape: tuple = ()) -> np.ndarray:
    """``x`` as a float64 numpy array; ``shape`` entries of ``None`` match any size.

    Accepts numpy arrays, CPU/GPU torch tensors and nested lists.
    """
    if hasattr(x, "detach"):  # torch tensor, without importing torch here
        x = x.detach().cpu().numpy()
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{func}: {arg} expected a numeric array, got {type(x).__name__}") from None
    _check_shape(arr, func, arg, shape)
    return arr


def as_index(x: Any, func: str, arg: str, shape: tuple = ()) -> np.ndarray:
    """``x`` as an int64 numpy array of the given shape."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    arr = np.asarray(x)
    if arr.size == 0:
        arr = arr.astype(np.int64).reshape([0 if s is None else s for s in shape] or arr.shape)
    if not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"{func}: {arg} expected an integer array, got dtype {arr.dtype}")
    arr = arr.astype(np.int64)
    _check_shape(arr, func, arg, shape)
    return arr


def as_transform(T: Any, func: str, arg: str) -> np.ndarray:
    """A finite ``(4, 4) float64`` rigid transform."""
    arr = as_f64(T, func, arg, (4, 4))
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{func}: {arg} expected a finite (4, 4) transform, got non-finite entries")
    return arr


def apply_transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``points (N, 3)`` mapped by ``T (4, 4)``: ``points @ R.T + t``."""
    return points @ T[:3, :3].T + T[:3, 3]

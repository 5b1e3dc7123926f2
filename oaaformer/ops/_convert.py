"""Input conversion and validation shared by every wrapper around the C++ core.

The C++ kernels take C-contiguous float32 ``(N, 3)`` points and int64 ``(B,)`` lengths. These
helpers turn what users pass (numpy arrays or CPU torch tensors, any layout, float32/float64)
into exactly that, raising ``TypeError``/``ValueError`` in the project format
``<func>: <arg> <expected>, got <actual>``, and turn numpy results back into the caller's kind.

Typical use (also by ``oaaformer.registration``)::

    kind = array_kind(points, "my_op", "points")          # "numpy" or "torch"
    pts = as_float_array(points, "my_op", "points", shape=(None, 3))   # (N, 3) float32
    lens = as_lengths(lengths, "my_op", "lengths", total=len(pts))     # (B,) int64
    w = as_float_array(weights, "my_op", "weights", shape=(len(pts),)) # (N,) float32
    out = _ext.my_op(pts, lens, ...)                       # numpy results
    return to_kind(out, kind)                              # numpy in -> numpy out, torch -> torch

Finiteness of coordinates is checked by the C++ core (without the GIL); ``check_finite=True``
checks here instead for arrays that never reach a C++ check.
"""

from __future__ import annotations

import numbers
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["array_kind", "as_float_array", "as_points", "as_lengths", "as_real", "as_int", "to_kind", "is_torch"]


def is_torch(x: Any) -> bool:
    """True for a ``torch.Tensor`` (without importing torch when the caller never did)."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def array_kind(x: Any, func: str, arg: str) -> str:
    """``"torch"`` for a CPU tensor, ``"numpy"`` for an ndarray; TypeError/ValueError otherwise."""
    if isinstance(x, np.ndarray):
        return "numpy"
    if is_torch(x):
        if x.device.type != "cpu":
            raise ValueError(
                f"{func}: {arg} must be a CPU tensor or numpy array, got a tensor on {x.device}; call .cpu() first"
            )
        return "torch"
    raise TypeError(f"{func}: {arg} must be a numpy array or CPU torch tensor, got {type(x).__name__}")


def _to_numpy(x: Any, func: str, arg: str) -> np.ndarray:
    if array_kind(x, func, arg) == "torch":
        x = x.detach()
        try:
            return x.numpy()
        except TypeError as e:  # e.g. bfloat16 has no numpy dtype
            raise TypeError(f"{func}: {arg} must be float32 or float64, got {x.dtype}") from e
    return x


def _shape_str(shape: Sequence[int | None]) -> str:
    names = iter("NMKLPQ")
    return "(" + ", ".join(next(names) if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def as_float_array(
    x: Any,
    func: str,
    arg: str,
    shape: Sequence[int | None] = (None, 3),
    check_finite: bool = False,
    dtype: Any = np.float32,
) -> np.ndarray:
    """Contiguous ``dtype`` (float32 unless given, e.g. float64 for the pose estimators)
    copy-or-view of ``x`` with the given shape (None = any size).

    Accepts float32/float64 numpy arrays or CPU tensors (non-contiguous or other-precision
    input is converted). Other dtypes raise TypeError; a wrong ndim or shape raises ValueError.
    """
    a = _to_numpy(x, func, arg)
    if a.dtype not in (np.float32, np.float64):
        raise TypeError(f"{func}: {arg} must be float32 or float64, got {a.dtype}")
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        raise ValueError(
            f"{func}: {arg} must be {_shape_str(shape)} {np.dtype(dtype).name}, got shape {tuple(a.shape)} {a.dtype}"
        )
    a = np.ascontiguousarray(a, dtype=dtype)
    if check_finite and not np.isfinite(a).all():
        raise ValueError(f"{func}: {arg} must have finite values, got NaN or Inf")
    return a


def as_points(x: Any, func: str, arg: str = "points") -> np.ndarray:
    """``(N, 3)`` float32 C-contiguous points (see :func:`as_float_array`)."""
    return as_float_array(x, func, arg, shape=(None, 3))


def as_lengths(x: Any, func: str, arg: str, total: int | None = None) -> np.ndarray:
    """``(B,)`` int64 cloud sizes, entries >= 0, summing to ``total`` when given.

    Accepts integer numpy arrays, CPU tensors, or lists/tuples of ints.
    """
    if isinstance(x, (list, tuple)):
        a = np.asarray(x)
        if a.size == 0:
            a = a.astype(np.int64)
    else:
        a = _to_numpy(x, func, arg)
    if a.dtype == np.bool_ or not np.issubdtype(a.dtype, np.integer):
        raise TypeError(f"{func}: {arg} must be integer (int64), got {a.dtype}")
    if a.ndim != 1:
        raise ValueError(f"{func}: {arg} must be (B,) int64, got shape {tuple(a.shape)}")
    a = np.ascontiguousarray(a, dtype=np.int64)
    if (a < 0).any():
        raise ValueError(f"{func}: {arg} entries must be >= 0, got {a[a < 0][0]} at index {int(np.argmax(a < 0))}")
    if total is not None and int(a.sum()) != total:
        raise ValueError(f"{func}: {arg} must sum to {total} (the number of points), got sum {int(a.sum())}")
    return a


def as_real(x: Any, func: str, arg: str, positive: bool = True) -> float:
    """A finite Python float (> 0 when ``positive``); TypeError for non-numbers and bools."""
    if is_torch(x) and x.numel() == 1:
        x = x.item()
    if isinstance(x, np.ndarray) and x.ndim == 0:
        x = x.item()
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, numbers.Real):
        raise TypeError(f"{func}: {arg} must be a real number, got {type(x).__name__}")
    v = float(x)
    if not np.isfinite(v) or (positive and v <= 0):
        raise ValueError(f"{func}: {arg} must be a finite number{' > 0' if positive else ''}, got {v}")
    return v


def as_int(x: Any, func: str, arg: str, minimum: int | None = None) -> int:
    """A Python int (>= ``minimum`` when given); TypeError for floats and bools."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, numbers.Integral):
        raise TypeError(f"{func}: {arg} must be an int, got {type(x).__name__}")
    v = int(x)
    if minimum is not None and v < minimum:
        raise ValueError(f"{func}: {arg} must be >= {minimum}, got {v}")
    return v


def to_kind(out: Any, kind: str) -> Any:
    """Numpy result(s) -> the caller's kind: unchanged for ``"numpy"``, ``torch.from_numpy``
    (zero-copy) for ``"torch"``. Tuples (including NamedTuples) are converted element-wise."""
    if isinstance(out, tuple):
        conv = [to_kind(o, kind) for o in out]
        return type(out)(*conv) if hasattr(out, "_fields") else tuple(conv)
    if kind == "torch" and isinstance(out, np.ndarray):
        import torch

        return torch.from_numpy(out)
    return out

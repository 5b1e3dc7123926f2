"""Input conversion for the pose estimators, on top of ``oaaformer.ops._convert``.

Estimators take numpy arrays or CPU torch tensors (float32/float64); points go to the core as
C-contiguous float64, features as float32. ``to_host`` also accepts CUDA tensors (the model's
outputs) and copies them to the CPU.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from oaaformer.ops._convert import array_kind, as_float_array, as_int, as_real, is_torch

__all__ = [
    "array_kind",
    "as_float_array",
    "as_int",
    "as_real",
    "f64",
    "f32_opt",
    "f64_opt",
    "to_host",
    "is_torch",
    "num_threads_arg",
]


def f64(x: Any, func: str, arg: str, shape: Sequence[int | None]) -> np.ndarray:
    """C-contiguous float64 array with ``shape`` (None = any size)."""
    return as_float_array(x, func, arg, shape=shape, dtype=np.float64)


def f64_opt(x: Any, func: str, arg: str, shape: Sequence[int | None]) -> np.ndarray | None:
    return None if x is None else f64(x, func, arg, shape)


def f32_opt(x: Any, func: str, arg: str, shape: Sequence[int | None]) -> np.ndarray | None:
    return None if x is None else as_float_array(x, func, arg, shape=shape, dtype=np.float32)


def to_host(x: Any) -> Any:
    """A torch tensor (any device, any autograd state) -> its CPU copy; anything else as is."""
    if is_torch(x):
        return x.detach().cpu()
    return x


def num_threads_arg(n: int | None, func: str) -> int:
    """``None`` -> ``oaaformer.ops.get_num_threads()``; else an int >= 1, capped at the
    hardware thread count (with a warning)."""
    if n is None:
        from oaaformer.ops import get_num_threads

        return int(get_num_threads())
    from oaaformer.ops._threads import cap_threads

    return cap_threads(as_int(n, func, "num_threads", minimum=1), f"{func}: num_threads")

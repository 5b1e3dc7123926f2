"""The process's random number generator states as plain data, and their exact restoration.

Layout (everything loads with ``torch.load(weights_only=True)``)::

    {"python": [version, [625 ints], gauss_next or None],          # random.getstate()
     "numpy":  {"bit_generator": "MT19937", "state": {"key": [624 ints], "pos": int},
                "has_gauss": int, "gauss": float},                 # np.random's global RandomState
     "torch":  uint8 tensor,                                       # torch.get_rng_state()
     "cuda":   uint8 tensor or None}                               # torch.cuda.get_rng_state(device)

:func:`restore_rng_state` also takes the older layout (``random.getstate()`` and
``np.random.get_state()`` tuples, the latter holding a ``uint32`` numpy array).
"""

from __future__ import annotations

import random
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

__all__ = ["capture_rng_state", "restore_rng_state", "plain_rng_state"]


def capture_rng_state(device: torch.device | None = None) -> dict[str, Any]:
    """The python, numpy, torch (and, for a CUDA ``device``, CUDA) generator states as plain data."""
    device = torch.device(device) if device is not None else None
    cuda = torch.cuda.get_rng_state(device) if device is not None and device.type == "cuda" else None
    return plain_rng_state(
        {
            "python": random.getstate(),
            "numpy": np.random.get_state(legacy=False),  # noqa: NPY002 (the global generator is the subject)
            "torch": torch.get_rng_state(),
            "cuda": cuda,
        }
    )


def _python_state(state) -> list:
    if not isinstance(state, (tuple, list)) or len(state) != 3 or not isinstance(state[1], (tuple, list)):
        raise ValueError(f"rng state: 'python' must be [version, [ints], gauss_next], got {type(state).__name__}")
    version, internal, gauss_next = state
    return [int(version), [int(v) for v in internal], None if gauss_next is None else float(gauss_next)]


def _numpy_state(state) -> dict:
    if isinstance(state, (tuple, list)):  # np.random.get_state(): (name, key, pos, has_gauss, gauss)
        if len(state) != 5:
            raise ValueError(f"rng state: 'numpy' tuple must have 5 entries, got {len(state)}")
        state = {
            "bit_generator": state[0],
            "state": {"key": state[1], "pos": state[2]},
            "has_gauss": state[3],
            "gauss": state[4],
        }
    if not isinstance(state, Mapping) or not isinstance(state.get("state"), Mapping):
        raise ValueError(f"rng state: 'numpy' must be a bit generator state dict, got {type(state).__name__}")
    key = state["state"]["key"]
    key = key.tolist() if hasattr(key, "tolist") else [int(v) for v in key]
    return {
        "bit_generator": str(state["bit_generator"]),
        "state": {"key": [int(v) for v in key], "pos": int(state["state"]["pos"])},
        "has_gauss": int(state.get("has_gauss", 0)),
        "gauss": float(state.get("gauss", 0.0)),
    }


def _byte_tensor(value, name: str) -> torch.Tensor | None:
    if value is None:
        return None
    if not isinstance(value, torch.Tensor) or value.dtype != torch.uint8:
        raise ValueError(
            f"rng state: {name!r} must be a uint8 tensor, got {getattr(value, 'dtype', type(value).__name__)}"
        )
    return value.detach().cpu().clone()


def plain_rng_state(state: Mapping[str, Any]) -> dict[str, Any]:
    """Either layout (see the module docstring) as the plain one; None stays None."""
    if state is None:
        return None
    if not isinstance(state, Mapping):
        raise ValueError(f"rng state must be a dict with keys python, numpy, torch, cuda, got {type(state).__name__}")
    return {
        "python": _python_state(state["python"]),
        "numpy": _numpy_state(state["numpy"]),
        "torch": _byte_tensor(state["torch"], "torch"),
        "cuda": _byte_tensor(state.get("cuda"), "cuda"),
    }


def restore_rng_state(state: Mapping[str, Any], device: torch.device | None = None) -> None:
    """Set the python, numpy and torch generators (and CUDA's, for a CUDA ``device`` when the state
    has one) to ``state`` (either layout), so they continue exactly where they were captured."""
    plain = plain_rng_state(state)
    version, internal, gauss_next = plain["python"]
    random.setstate((version, tuple(internal), gauss_next))
    numpy_state = dict(plain["numpy"])
    numpy_state["state"] = {
        "key": np.asarray(numpy_state["state"]["key"], dtype=np.uint32),
        "pos": numpy_state["state"]["pos"],
    }
    np.random.set_state(numpy_state)  # noqa: NPY002 (the global generator is the subject)
    torch.set_rng_state(plain["torch"])
    device = torch.device(device) if device is not None else None
    if plain["cuda"] is not None and device is not None and device.type == "cuda" and torch.cuda.is_available():
        torch.cuda.set_rng_state(plain["cuda"], device)

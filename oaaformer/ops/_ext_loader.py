"""Lazy access to the compiled core with an actionable ImportError."""

from __future__ import annotations

import functools


@functools.cache
def ext():
    """The private module ``oaaformer._ext``."""
    try:
        from oaaformer import _ext
    except ImportError as e:  # pragma: no cover - only on a broken install
        raise ImportError(
            "oaaformer._ext (the C++ core) is not built: run "
            "`pip install -e .` in the repository (needs g++ and CMake from pip)"
        ) from e
    return _ext

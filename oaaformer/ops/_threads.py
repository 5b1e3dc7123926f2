"""Thread count of the C++ ops: ``set_num_threads(n)`` > env ``OAAFORMER_NUM_THREADS`` > all
hardware threads. Results never depend on it (every query/voxel is computed independently).

A count above the hardware's thread count is capped at it with a :class:`ThreadCountWarning`
(OpenMP would try to start that many threads; tens of thousands exhaust the process). The C++
core caps it again for callers that bypass Python."""

from __future__ import annotations

import os
import sys
import warnings

from ._convert import as_int

ENV_VAR = "OAAFORMER_NUM_THREADS"
_requested: int | None = None
_warned_env: str | None = None


class ThreadCountWarning(UserWarning):
    """A requested thread count was above the hardware's and was capped."""


def _hardware_threads() -> int:
    from oaaformer import _ext

    return max(1, int(_ext.hardware_threads()))


def _caller_stacklevel() -> int:
    """The ``stacklevel`` that points a warning at the first frame outside this package."""
    package = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    frame, level = sys._getframe(1), 1
    while frame is not None and os.path.abspath(frame.f_code.co_filename).startswith(package + os.sep):
        frame, level = frame.f_back, level + 1
    return level


def cap_threads(n: int, what: str) -> int:
    """``n`` capped at the hardware thread count, warning (naming ``what``) when it was above."""
    hw = _hardware_threads()
    if n > hw:
        warnings.warn(
            f"{what}={n} is more than the {hw} hardware thread(s); using {hw}",
            ThreadCountWarning,
            stacklevel=_caller_stacklevel(),
        )
        return hw
    return n


def set_num_threads(n: int | None) -> None:
    """Use ``n >= 1`` threads in every op (capped at the hardware's count, with a warning);
    ``None`` restores the default (env var, else all)."""
    global _requested
    _requested = None if n is None else cap_threads(as_int(n, "set_num_threads", "n", minimum=1), "set_num_threads: n")


def get_num_threads() -> int:
    """The thread count the ops use now (>= 1, at most the hardware's)."""
    global _warned_env
    if _requested is not None:
        return _requested
    env = os.environ.get(ENV_VAR, "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"get_num_threads: environment variable {ENV_VAR} must be an int >= 1, got {env!r}")
        hw = _hardware_threads()
        if n > hw:
            if _warned_env != env:  # once per value, not once per op call
                _warned_env = env
                warnings.warn(
                    f"environment variable {ENV_VAR}={n} is more than the {hw} hardware thread(s); using {hw}",
                    ThreadCountWarning,
                    stacklevel=_caller_stacklevel(),
                )
            return hw
        return n
    return _hardware_threads()

"""The one place that turns a ``device`` argument into a torch device.

``None`` means CUDA when a GPU is available, else the CPU. The register API, ``eval``, ``train``
and the tools all resolve their ``--device`` / ``device=`` through :func:`resolve_device`, so they
accept the same values and refuse a missing GPU with the same message.
"""

from __future__ import annotations

import torch

__all__ = ["resolve_device", "default_device"]


def default_device() -> str:
    """``"cuda"`` when torch sees a CUDA GPU, else ``"cpu"``."""
    return "cuda" if torch.cuda.is_available() else "cpu"


def resolve_device(
    device=None, caller: str | None = "device", error: type[Exception] = ValueError, flag: str | None = None
) -> torch.device:
    """``device`` (None, ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or a ``torch.device``) -> ``torch.device``.

    Args:
        device: the requested device; None picks :func:`default_device`.
        caller: prefix of the error message (``"register"``, ``"oaaformer bench"``); None: no prefix
            (the caller adds its own).
        error: the exception type to raise (each caller's own input-error type).
        flag: how the caller names the argument (``"--device"`` on a command line); default
            ``"device"``.

    Raises:
        error: an unknown device, or CUDA requested on a machine without a CUDA GPU.
    """
    name = flag or "device"
    prefix = f"{caller}: " if caller else ""
    if device is None:
        return torch.device(default_device())
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise error(f"{prefix}{name} must be cpu, cuda or cuda:N, got {device!r}") from None
    if dev.type not in ("cpu", "cuda"):
        raise error(f"{prefix}{name} must be cpu, cuda or cuda:N, got {device!r}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise error(
            f"{prefix}{name} {str(dev)!r} requested, but CUDA is not available (torch "
            f"{torch.__version__}, CUDA build {torch.version.cuda or 'none'}); use {name} cpu"
        )
    return dev

"""The exception and warning types of the user-facing API (``register``, ``load_model``, the CLI)."""

from __future__ import annotations

__all__ = ["OAAFormerWarning", "RegistrationInputError", "MissingExtraError", "EXTRAS", "require_extra"]


class OAAFormerWarning(UserWarning):
    """Input problems the API fixed or suspects (units, downsampling, untrained weights)."""


class RegistrationInputError(ValueError):
    """Inputs that cannot be registered (identical clouds, too few points, bad arguments)."""


class MissingExtraError(ImportError):
    """A feature needs an optional dependency that is not installed (or does not import); the
    message names the feature and the extra that installs it, e.g. ``pip install "oaaformer[open3d]"``."""


# optional module -> (what it is called, the extra of oaaformer that installs it, what needs it)
EXTRAS = {
    "open3d": ("Open3D", "open3d", "FPFH features, the RANSAC estimator, the KITTI ICP ground-truth cache"),
    "matplotlib": ("matplotlib", "viz", "--viz figures"),
    "tensorboard": ("TensorBoard", "train", "TensorBoard logs of training runs"),
}


def require_extra(module: str, feature: str):
    """Import and return the optional ``module`` (a key of :data:`EXTRAS`) that ``feature`` needs.

    Raises:
        MissingExtraError: the module is not installed (the message says which extra installs it)
            or it is installed but fails to import (the message gives the import error).
    """
    import importlib

    title, extra, _ = EXTRAS[module]
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        hint = f'pip install "oaaformer[{extra}]"'
        if isinstance(exc, ModuleNotFoundError) and (exc.name or "").split(".")[0] == module:
            message = f"{feature} needs {title}, which is not installed: {hint}"
        else:
            message = f"{feature} needs {title}, which is installed but does not import ({exc})"
            if module == "open3d" and "libusb" in str(exc):
                message += (
                    "; its wheel needs the system library libusb-1.0 (Debian/Ubuntu: apt-get install libusb-1.0-0)"
                )
            else:
                message += f"; reinstall it: {hint}"
        raise MissingExtraError(message) from exc

"""The exception and warning types of the user-facing API (``register``, ``load_model``, the CLI)."""

from __future__ import annotations

__all__ = ["OAAFormerWarning", "RegistrationInputError"]


class OAAFormerWarning(UserWarning):
    """Input problems the API fixed or suspects (units, downsampling, untrained weights)."""


class RegistrationInputError(ValueError):
    """Inputs that cannot be registered (identical clouds, too few points, bad arguments)."""

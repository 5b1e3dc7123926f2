"""Models: :class:`OAAFormer` and :func:`build_model`."""

from __future__ import annotations

import os

from .oaaformer import OAAFormer


def build_model(cfg) -> OAAFormer:
    """The network for a :class:`oaaformer.config.Config` (``oaaformer.load_config(...)``) or a
    preset name / YAML path."""
    from ..config import Config, load_config

    if isinstance(cfg, (str, os.PathLike)):
        cfg = load_config(cfg)
    if not isinstance(cfg, Config):
        raise TypeError(
            f"build_model: cfg must be an oaaformer Config (oaaformer.load_config(...)) or a "
            f"preset name, got {type(cfg).__name__}"
        )
    return OAAFormer(cfg)


__all__ = ["OAAFormer", "build_model"]

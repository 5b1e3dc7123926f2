"""oaaformer: learned point cloud registration (OAAFormer) on a fast C++17 core.

Pose convention everywhere: a 4x4 ``transform`` maps source points onto the reference (target)
cloud, ``ref ~= src @ R.T + t`` (metres for the scene presets).

Submodules are imported lazily so that ``import oaaformer`` stays cheap and has no side effects.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> "module:attribute"
_LAZY = {
    "load_config": "oaaformer.config:load_config",
    "Config": "oaaformer.config:Config",
    "build_model": "oaaformer.models:build_model",
    "compute_loss": "oaaformer.losses:compute_loss",
    "RegistrationResult": "oaaformer.registration:RegistrationResult",
    "register": "oaaformer.api:register",
    "register_many": "oaaformer.api:register_many",
    "load_model": "oaaformer.pretrained:load_model",
}
_SUBMODULES = {
    "ops",
    "registration",
    "data",
    "modules",
    "models",
    "losses",
    "metrics",
    "config",
    "io",
    "engine",
    "evaluation",
    "api",
    "pretrained",
    "prepare",
    "errors",
    "device",
    "demo",
    "viz",
}

__all__ = sorted(_LAZY) + ["__version__"]


def __getattr__(name: str):
    if name in _LAZY:
        module, attr = _LAZY[name].split(":")
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return importlib.import_module(f"oaaformer.{name}")
    raise AttributeError(f"module 'oaaformer' has no attribute {name!r}")

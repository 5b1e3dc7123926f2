"""Configuration: typed dataclass schema + packaged YAML presets + ``key=value`` overrides."""

from .loader import (
    PROTOCOL_SECTIONS,
    apply_overrides,
    available_presets,
    config_from_dict,
    config_to_dict,
    load_config,
    with_protocol_of,
)
from .schema import Config

__all__ = [
    "Config",
    "load_config",
    "apply_overrides",
    "available_presets",
    "config_from_dict",
    "config_to_dict",
    "with_protocol_of",
    "PROTOCOL_SECTIONS",
]

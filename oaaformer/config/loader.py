"""Load presets (packaged YAML overlays on the schema defaults) and apply ``a.b=c`` overrides."""

from __future__ import annotations

import copy
import dataclasses
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Union

import yaml

from .schema import Config, ModelSwitches

PRESET_DIR = Path(__file__).resolve().parent.parent / "presets"
_SWITCHES = {f.name for f in dataclasses.fields(ModelSwitches)}


def available_presets() -> list:
    """Names of the packaged presets (``oaaformer/presets/*.yaml``, ablations excluded)."""
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ValueError(f"load_config: {path} is not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"load_config: {path} must hold a mapping at top level, got {type(data).__name__}")
    return data


def _resolve_preset(name: str | Path) -> dict[str, Any]:
    path = Path(name)
    if path.suffix in (".yaml", ".yml"):
        if not path.is_file():
            raise FileNotFoundError(f"load_config: config file {path} does not exist")
        data = _read_yaml(path)
    else:
        path = PRESET_DIR / f"{name}.yaml"
        if not path.is_file():
            raise ValueError(
                f"load_config: unknown preset {name!r}; expected one of {available_presets()} or a .yaml path"
            )
        data = _read_yaml(path)
    base = data.pop("base", None)  # presets may inherit from another preset
    if base is not None:
        merged = _resolve_preset(base)
        _deep_merge(merged, data)
        return merged
    return data


def _deep_merge(dst: dict[str, Any], src: Mapping[str, Any]) -> None:
    for key, value in src.items():
        if isinstance(value, Mapping) and isinstance(dst.get(key), dict):
            _deep_merge(dst[key], value)
        else:
            dst[key] = copy.deepcopy(value)


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """Check/convert ``value`` against a dataclass field type hint."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is Union or origin is types.UnionType:  # Optional[X] or X | None
        if value is None:
            return None
        inner = [a for a in args if a is not type(None)]
        return _coerce(value, inner[0], where)
    if origin is list:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"load_config: {where} expects a list, got {value!r}")
        return [_coerce(v, args[0], where) for v in value] if args else list(value)
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise ValueError(f"load_config: {where} expects true/false, got {value!r}")
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ValueError(f"load_config: {where} expects an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, str):  # YAML 1.1 reads "1e-3" (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"load_config: {where} expects a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ValueError(f"load_config: {where} expects a string, got {value!r}")
        return value
    return value


def _build(cls, data: Mapping[str, Any], where: str):
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ValueError(
            f"load_config: unknown key(s) {sorted(unknown)} in {where or 'config'}; expected some of {sorted(fields)}"
        )
    kwargs = {}
    for name, value in data.items():
        key = f"{where}.{name}" if where else name
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            if not isinstance(value, Mapping):
                raise ValueError(f"load_config: {key} must be a mapping, got {value!r}")
            base = dataclasses.asdict(hint())
            _deep_merge(base, value)
            kwargs[name] = _build(hint, base, key)
        else:
            kwargs[name] = _coerce(value, hint, key)
    out = cls(**kwargs)
    if cls is Config:  # every loaded config: presets, YAML, overrides, checkpoints
        from .validate import validate_config

        validate_config(out)
    return out


def _parse_override(text: str) -> dict[str, Any]:
    if "=" not in text:
        raise ValueError(f"load_config: override {text!r} must look like key=value (e.g. backbone.num_stages=3)")
    key, raw = text.split("=", 1)
    value = yaml.safe_load(raw) if raw.strip() else None
    return _nest(key.strip(), value)


def _nest(dotted: str, value: Any) -> dict[str, Any]:
    parts = dotted.split(".")
    if len(parts) == 1 and parts[0] in _SWITCHES:
        parts = ["model", parts[0]]  # ablation switches are accepted at top level
    out: dict[str, Any] = {}
    cur = out
    for p in parts[:-1]:
        cur = cur.setdefault(p, {})
    cur[parts[-1]] = value
    return out


def config_from_dict(data: Mapping[str, Any]) -> Config:
    """Rebuild a Config from :func:`config_to_dict` output (e.g. stored in a checkpoint)."""
    base = dataclasses.asdict(Config())
    _deep_merge(base, data)
    return _build(Config, base, "")


def config_to_dict(cfg: Config) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def load_config(name: str | Path = "3dmatch", *overrides: str, **kwargs: Any) -> Config:
    """Load a preset and apply overrides.

    Args:
        name: preset name (``3dmatch``, ``kitti``, ``modelnet``, ``synthetic``, ``synthetic-scenes``,
            ``tiny``, ...) or a path to a YAML file (which may say ``base: <preset>``).
        overrides: strings ``"section.key=value"`` (value parsed as YAML), e.g. ``"fine.num_heads=2"``.
        kwargs: ``section={...}`` mappings, ablation switches by name (``soft_matching=False``),
            or dotted keys via ``**{"backbone.num_stages": 3}``.

    Returns:
        A validated :class:`Config`; unknown keys or wrong types raise ``ValueError``.
    """
    data = dataclasses.asdict(Config())
    _deep_merge(data, _resolve_preset(name))
    for text in overrides:
        _deep_merge(data, _parse_override(text))
    for key, value in kwargs.items():
        if isinstance(value, Mapping) and key in data and isinstance(data[key], dict):
            _deep_merge(data, {key: dict(value)})
        else:
            _deep_merge(data, _nest(key, value))
    return _build(Config, data, "")


PROTOCOL_SECTIONS = ("pose", "eval")  # how outputs are scored, not what the network computes


def with_protocol_of(cfg: Config, source: Config) -> Config:
    """``cfg`` with the evaluation-protocol sections (:data:`PROTOCOL_SECTIONS`: estimator radii,
    RR thresholds) of ``source``; the network sections stay ``cfg``'s."""
    return dataclasses.replace(cfg, **{k: getattr(source, k) for k in PROTOCOL_SECTIONS})


def apply_overrides(cfg: Config, overrides: Iterable[str]) -> Config:
    data = config_to_dict(cfg)
    for text in overrides:
        _deep_merge(data, _parse_override(text))
    return _build(Config, data, "")

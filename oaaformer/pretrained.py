"""Pretrained weights: the bundled checkpoints and loading a model from weights.

``oaaformer/weights/`` holds the bundled checkpoints (``<name>.pth``, described in
docs/model_card.md). This module names them, finds the file behind a weights argument (a bundled
name or a checkpoint path) and builds the network from it (:func:`load_model`, cached per weights
file, config and device).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import torch

from .device import resolve_device
from .errors import RegistrationInputError

__all__ = [
    "WEIGHTS_DIR",
    "BUNDLED",
    "DEFAULT_WEIGHTS",
    "DEMO_WEIGHTS",
    "DEMO_FALLBACK_WEIGHTS",
    "UNTRAINED",
    "WeightsNotAvailableError",
    "ModelInfo",
    "bundled_weights",
    "is_bundled_name",
    "weights_path",
    "demo_weights_name",
    "load_model",
    "resolve_config",
]

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
# bundled weights name -> the preset it was trained with; see docs/model_card.md
BUNDLED = {"indoor": "3dmatch", "scenes": "synthetic-scenes", "objects": "synthetic", "objects-tiny": "tiny"}
DEFAULT_WEIGHTS = "indoor"  # indoor scans, 2.5 cm voxels (trained on real 3DMatch fragments)
DEMO_WEIGHTS = "objects"  # the demo's object-scale model
# a small model trained on the CPU: the demo's weights where 'objects' is not installed
DEMO_FALLBACK_WEIGHTS = "objects-tiny"
UNTRAINED = "untrained"


class WeightsNotAvailableError(FileNotFoundError):
    """The requested bundled weights are not shipped with this installation."""


@dataclass
class ModelInfo:
    """Where a loaded model came from (``model.oaaformer_info``)."""

    weights: str  # checkpoint path, bundled name, or "UNTRAINED"
    trained: bool
    config_name: str
    voxel_size: float
    units: str
    step: int | None = None
    package_version: str | None = None


_MODEL_CACHE: dict[tuple, torch.nn.Module] = {}
_MODEL_CACHE_SIZE = 3


def bundled_weights() -> dict[str, Path]:
    """Bundled checkpoints present in this installation: ``{name: path}``."""
    if not WEIGHTS_DIR.is_dir():
        return {}
    return {p.stem: p for p in sorted(WEIGHTS_DIR.glob("*.pth"))}


def is_bundled_name(weights: str) -> bool:
    """Whether a weights argument is a bundled name (no folder, no suffix) rather than a path."""
    return os.sep not in weights and "/" not in weights and not Path(weights).suffix


def weights_path(weights: str, caller: str = "load_model") -> Path:
    """The file behind a bundled weights name (``'scenes'``, ``'objects'``, ...) or a checkpoint path.

    Raises:
        WeightsNotAvailableError: a bundled name whose file is not shipped in this installation.
        FileNotFoundError: a path that does not exist.
    """
    if is_bundled_name(weights):
        path = WEIGHTS_DIR / f"{weights}.pth"
        if not path.is_file():
            have = sorted(bundled_weights())
            known = ", ".join(repr(n) for n in BUNDLED)
            raise WeightsNotAvailableError(
                f"{caller}: bundled weights {weights!r} are not available in this installation "
                f"({path} is missing; bundled now: {', '.join(have) if have else 'none yet'}; "
                f"planned: {known}); pass weights=<checkpoint.pth> (CLI: --weights), e.g. one "
                f"trained with `oaaformer train`"
            )
        return path
    path = Path(weights)
    if not path.exists():
        raise FileNotFoundError(f"{caller}: weights file {str(path)!r} does not exist")
    return path


def demo_weights_name() -> str:
    """The weights ``oaaformer demo`` uses: bundled ``objects``, else the CPU-trained
    ``objects-tiny``, else ``"untrained"`` (labelled UNTRAINED in every output)."""
    have = bundled_weights()
    for name in (DEMO_WEIGHTS, DEMO_FALLBACK_WEIGHTS):
        if name in have:
            return name
    return UNTRAINED


def resolve_config(config, caller: str = "load_model"):
    """A preset name or ``.yaml`` path -> its Config; a Config or None pass through."""
    from .config import Config, load_config

    if config is None or isinstance(config, Config):
        return config
    if isinstance(config, (str, os.PathLike)):
        return load_config(config)
    raise TypeError(f"{caller}: config must be a preset name, a .yaml path or a Config, got {type(config).__name__}")


def load_model(weights: str | os.PathLike | None = None, config=None, device=None) -> torch.nn.Module:
    """Build the network and load its weights, in eval mode on ``device``.

    Args:
        weights: ``None`` (the bundled :data:`DEFAULT_WEIGHTS`), a bundled name (``'indoor'``,
            ``'scenes'``, ``'objects'``), a checkpoint path (any config: its stored config, voxel size and
            neighbour limits are used), or ``'untrained'`` (random weights, seeded; for smoke
            tests and the demo before weights exist - results are meaningless).
        config: preset name, ``.yaml`` path or Config. Used for ``'untrained'`` (default the
            ``'synthetic'`` preset) and for checkpoints that store no config; with a
            self-describing checkpoint it replaces the stored config (its weights must fit).
        device: ``'cpu'``, ``'cuda'`` or None (CUDA if available).

    Returns:
        The model (``model.cfg`` its Config, ``model.oaaformer_info`` a :class:`ModelInfo`).
        Models are cached per (weights file, config, device).

    Raises:
        WeightsNotAvailableError: bundled weights not shipped in this installation.
        FileNotFoundError / CheckpointError: missing or corrupt checkpoint.
        CheckpointMismatchError: the weights do not fit the config (lists the keys).
    """
    from . import __version__
    from .config import config_from_dict, config_to_dict
    from .io import load_checkpoint, load_state_checked
    from .models import build_model

    dev = resolve_device(device, "register", RegistrationInputError)
    cfg = resolve_config(config)
    if weights is None:
        weights = DEFAULT_WEIGHTS
    weights = str(weights) if isinstance(weights, os.PathLike) else weights
    if not isinstance(weights, str):
        raise TypeError(f"load_model: weights must be a path or a bundled name, got {type(weights).__name__}")
    cfg_key = None if cfg is None else repr(config_to_dict(cfg))

    if weights.lower() == UNTRAINED:
        cfg = cfg if cfg is not None else resolve_config(BUNDLED[DEMO_WEIGHTS])
        key = (UNTRAINED, repr(config_to_dict(cfg)), str(dev))
        if key in _MODEL_CACHE:
            return _MODEL_CACHE[key]
        with torch.random.fork_rng(devices=[]):  # seeded, without touching the caller's RNG
            torch.manual_seed(0)
            model = build_model(cfg)
        info = ModelInfo(
            "UNTRAINED", False, cfg.name, float(cfg.backbone.init_voxel_size), cfg.data.units, None, __version__
        )
        return _cache(key, _finish_model(model, info, dev))

    path = weights_path(weights, caller="load_model")
    label = weights if is_bundled_name(weights) else str(path)
    stat = path.stat()
    key = (str(path.resolve()), stat.st_mtime_ns, stat.st_size, cfg_key, str(dev))
    if key in _MODEL_CACHE:
        return _MODEL_CACHE[key]
    ckpt = load_checkpoint(path, map_location="cpu")
    if cfg is None:
        if ckpt.get("config") is None:
            raise RegistrationInputError(
                f"load_model: {str(path)!r} stores no config (a bare state dict); pass config=<preset> "
                f"naming the config it was trained with"
            )
        try:
            cfg = config_from_dict(ckpt["config"])
        except (ValueError, TypeError) as exc:
            raise RegistrationInputError(
                f"load_model: {str(path)!r} stores an invalid config: {' '.join(str(exc).split())}"
            ) from None
    if cfg.backbone.neighbor_limits is None and ckpt.get("neighbor_limits"):
        cfg = dataclasses.replace(
            cfg, backbone=dataclasses.replace(cfg.backbone, neighbor_limits=list(ckpt["neighbor_limits"]))
        )
    model = build_model(cfg)
    load_state_checked(model, ckpt, model_config=cfg)
    # a checkpoint saved before the first optimiser step holds initial weights
    info = ModelInfo(
        label,
        ckpt.get("step") != 0,
        cfg.name,
        float(cfg.backbone.init_voxel_size),
        cfg.data.units,
        ckpt.get("step"),
        ckpt.get("package_version"),
    )
    return _cache(key, _finish_model(model, info, dev))


def _finish_model(model, info: ModelInfo, dev: torch.device):
    model.eval()
    model.to(dev)
    model.oaaformer_info = info
    return model


def _cache(key, model):
    while len(_MODEL_CACHE) >= _MODEL_CACHE_SIZE:
        _MODEL_CACHE.pop(next(iter(_MODEL_CACHE)))
    _MODEL_CACHE[key] = model
    return model

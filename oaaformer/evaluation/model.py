"""Which weights an evaluation uses, and building the model from them.

Order: ``--weights PATH``; else the bundled ``oaaformer/weights/<config>.pth``; else, for the
synthetic benchmarks only, a freshly initialised model (seeded, so its cached outputs stay valid),
labelled UNTRAINED (smoke mode).

The network sections of the model's Config come from the checkpoint (what the weights were
trained with); the protocol sections, ``pose`` and ``eval`` (estimator radii, RR thresholds),
come from the evaluation's config (the preset or ``--config``, plus ``--set``), so that every
checkpoint of a preset is scored the same way however old it is.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Optional

from .errors import EvalError

__all__ = ["WeightsChoice", "bundled_weights_path", "choose_weights", "build_eval_model"]


@dataclass
class WeightsChoice:
    """``path`` None means untrained; ``checkpoint`` is the loaded dict (None when untrained)."""
    path: Optional[Path]
    source: str                      # "argument" | "bundled" | "untrained"
    sha256: Optional[str]
    checkpoint: Optional[Dict[str, Any]]
    model_cfg: Any                   # the Config the model is built from

    @property
    def untrained(self) -> bool:
        return self.path is None


def bundled_weights_path(config_name: str) -> Path:
    """The bundled weights trained with preset ``config_name`` (``oaaformer.api.BUNDLED`` names
    them: ``objects`` <- synthetic, ``scenes`` <- synthetic-scenes), else ``<config_name>.pth``."""
    from ..api import BUNDLED, WEIGHTS_DIR
    for name, preset in BUNDLED.items():
        if preset == config_name:
            return WEIGHTS_DIR / f"{name}.pth"
    return WEIGHTS_DIR / f"{config_name}.pth"


def _load_checkpoint(path: Path) -> Dict[str, Any]:
    try:
        from oaaformer.io.checkpoint import load_checkpoint
    except ImportError:  # pragma: no cover - io not available
        load_checkpoint = None
    if load_checkpoint is not None:
        try:
            return load_checkpoint(path)
        except (FileNotFoundError, ValueError) as exc:
            raise EvalError(str(exc)) from None
    import torch
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise EvalError(f"cannot read weights file {str(path)!r}: {type(exc).__name__}") from None
    return obj if isinstance(obj, dict) and "model" in obj else {"model": obj, "config": None}


def choose_weights(weights: Optional[str], cfg, benchmark: str, allow_untrained: bool, config_explicit: bool,
                   overrides=()) -> WeightsChoice:
    """Resolve the weights and the model's Config (see the module docstring).

    Raises:
        EvalError: missing/corrupt file, weights trained for another config, or no weights for a
            benchmark that needs them.
    """
    from oaaformer.config import apply_overrides, config_from_dict, with_protocol_of
    from .cache import file_sha256

    if weights is not None:
        path, source = Path(weights), "argument"
        if not path.is_file():
            raise EvalError(f"weights file {str(path)!r} does not exist")
    else:
        path, source = bundled_weights_path(cfg.name), "bundled"
        if not path.is_file():
            if not allow_untrained:
                raise EvalError(
                    f"no --weights given and the package has no bundled weights for config {cfg.name!r} "
                    f"(looked for {path}); pass --weights PATH (only the synthetic benchmarks run untrained)")
            return WeightsChoice(None, "untrained", None, None, cfg)
    ckpt = _load_checkpoint(path)
    ck_cfg = ckpt.get("config") if isinstance(ckpt.get("config"), dict) else None
    ck_name = ckpt.get("config_name") or (ck_cfg or {}).get("name")
    if ck_name is not None and ck_name != cfg.name:
        hint = ("" if config_explicit else f"; pass --config {ck_name} to evaluate them on {benchmark} anyway")
        raise EvalError(f"weights {str(path)!r} were trained with config {ck_name!r}, but this evaluation uses "
                        f"config {cfg.name!r}{hint}")
    model_cfg = cfg
    if ck_cfg is not None:
        try:
            model_cfg = apply_overrides(config_from_dict(ck_cfg), overrides)
        except ValueError as exc:
            raise EvalError(f"weights {str(path)!r} hold a config this version cannot read: {exc}") from None
        model_cfg = with_protocol_of(model_cfg, cfg)  # scored with the evaluation's protocol
    limits = ckpt.get("neighbor_limits")
    if model_cfg.backbone.neighbor_limits is None and limits:
        model_cfg = apply_overrides(model_cfg, [f"backbone.neighbor_limits={list(map(int, limits))}"])
    return WeightsChoice(path, source, file_sha256(path), ckpt, model_cfg)


def build_eval_model(choice: WeightsChoice, device: str):
    """The model in eval mode on ``device``, with the chosen weights (or seeded random init)."""
    import torch
    from oaaformer.models import build_model

    cfg = choice.model_cfg
    if choice.untrained:
        torch.manual_seed(cfg.train.seed)
    model = build_model(cfg)
    if not choice.untrained:
        try:
            from oaaformer.io.checkpoint import load_state_checked
            load_state_checked(model, choice.checkpoint, model_config=cfg)
        except ImportError:  # pragma: no cover
            try:
                model.load_state_dict(choice.checkpoint["model"], strict=True)
            except RuntimeError as exc:
                raise EvalError(f"weights {str(choice.path)!r} do not fit config {cfg.name!r}: "
                                f"{str(exc).splitlines()[0]}") from None
        except ValueError as exc:  # CheckpointMismatchError: weights of another architecture
            raise EvalError(str(exc)) from None
    return model.to(device).eval()

"""Which weights an evaluation uses, and building the model from them.

Order: ``--weights PATH`` or ``--weights NAME`` (a bundled name: ``oaaformer/weights/NAME.pth``);
else the bundled default of the evaluation's config (:data:`DEFAULT_BUNDLED`, e.g. the indoor
weights for 3DMatch / 3DLoMatch), else the bundled weights trained with that preset; else, for the
synthetic benchmarks only, a freshly initialised model (seeded, so its cached outputs stay valid),
labelled UNTRAINED (smoke mode).

The network sections of the model's Config come from the checkpoint (what the weights were
trained with, whatever preset that was); the protocol sections, ``pose`` and ``eval`` (estimator
radii, RR thresholds), come from the evaluation's config (the benchmark's preset or ``--config``,
plus ``--set``), so that every checkpoint is scored the same way however old it is. Weights
trained at another scale (voxel size / units) than the benchmark's are refused unless ``--config``
names the preset explicitly.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import EvalError

__all__ = [
    "WeightsChoice",
    "DEFAULT_BUNDLED",
    "bundled_weights_path",
    "resolve_weights_argument",
    "choose_weights",
    "build_eval_model",
]

# Evaluation config -> the bundled weights it uses when --weights is not given. 3DMatch / 3DLoMatch
# (config "3dmatch"): the best bundled indoor model; switch to "indoor" once oaaformer/weights/indoor.pth ships.
DEFAULT_BUNDLED = {"3dmatch": "indoor"}
_PATH_SUFFIXES = (".pth", ".pt", ".ckpt", ".tar", ".bin")


@dataclass
class WeightsChoice:
    """``path`` None means untrained; ``checkpoint`` is the loaded dict (None when untrained)."""

    path: Path | None
    source: str  # "argument" | "bundled" | "untrained"
    sha256: str | None
    checkpoint: dict[str, Any] | None
    model_cfg: Any  # the Config the model is built from

    @property
    def untrained(self) -> bool:
        return self.path is None


def bundled_weights_path(config_name: str) -> Path:
    """The bundled weights trained with preset ``config_name`` (``oaaformer.pretrained.BUNDLED`` names
    them: ``objects`` <- synthetic, ``scenes`` <- synthetic-scenes), else ``<config_name>.pth``."""
    from ..pretrained import BUNDLED, WEIGHTS_DIR

    if config_name in DEFAULT_BUNDLED:
        return WEIGHTS_DIR / f"{DEFAULT_BUNDLED[config_name]}.pth"
    for name, preset in BUNDLED.items():
        if preset == config_name:
            return WEIGHTS_DIR / f"{name}.pth"
    return WEIGHTS_DIR / f"{config_name}.pth"


def _bundled_names() -> list:
    from ..pretrained import WEIGHTS_DIR

    return sorted(p.stem for p in WEIGHTS_DIR.glob("*.pth")) if WEIGHTS_DIR.is_dir() else []


def resolve_weights_argument(weights: str) -> tuple:
    """``--weights`` value -> ``(path, source)``: an existing file (``"argument"``), else a bundled
    name such as ``scenes`` / ``indoor`` (``"bundled"``: ``oaaformer/weights/<name>.pth``)."""
    from ..pretrained import WEIGHTS_DIR

    path = Path(weights)
    if path.is_file():
        return path, "argument"
    looks_like_name = "/" not in weights and "\\" not in weights and not weights.lower().endswith(_PATH_SUFFIXES)
    if looks_like_name:
        bundled = WEIGHTS_DIR / f"{weights}.pth"
        if bundled.is_file():
            return bundled, "bundled"
        have = ", ".join(_bundled_names()) or "none"
        raise EvalError(
            f"--weights {weights!r} is neither a file nor a bundled name ({bundled} does not exist; "
            f"bundled: {have}); pass --weights PATH to a checkpoint or one of the bundled names"
        )
    raise EvalError(
        f"weights file {str(path)!r} does not exist; pass --weights PATH to a checkpoint "
        f"or a bundled name ({', '.join(_bundled_names()) or 'none'})"
    )


def _scale(cfg_dict: dict[str, Any]) -> tuple:
    return (float(cfg_dict["backbone"]["init_voxel_size"]), str(cfg_dict["data"].get("units", "m")))


def _load_checkpoint(path: Path) -> dict[str, Any]:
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


def choose_weights(
    weights: str | None, cfg, benchmark: str, allow_untrained: bool, config_explicit: bool, overrides=()
) -> WeightsChoice:
    """Resolve the weights and the model's Config (see the module docstring).

    Raises:
        EvalError: missing/corrupt file, weights trained for another config, or no weights for a
            benchmark that needs them.
    """
    from oaaformer.config import apply_overrides, config_from_dict, with_protocol_of

    from .cache import file_sha256

    if weights is not None:
        path, source = resolve_weights_argument(weights)
    else:
        path, source = bundled_weights_path(cfg.name), "bundled"
        if not path.is_file():
            if not allow_untrained:
                raise EvalError(
                    f"no --weights given and the package has no bundled weights for config {cfg.name!r} "
                    f"(looked for {path}); pass --weights PATH (only the synthetic benchmarks run untrained)"
                )
            return WeightsChoice(None, "untrained", None, None, cfg)
    ckpt = _load_checkpoint(path)
    ck_cfg = ckpt.get("config") if isinstance(ckpt.get("config"), dict) else None
    ck_name = ckpt.get("config_name") or (ck_cfg or {}).get("name")
    if ck_name is not None and ck_name != cfg.name and not config_explicit:
        # the network comes from the checkpoint's own config; only a different scale is refused
        from oaaformer.config import config_to_dict

        ck_scale = _scale(ck_cfg) if ck_cfg is not None else None
        ev_scale = _scale(config_to_dict(cfg))
        if ck_scale != ev_scale:
            got = f"voxel {ck_scale[0]:g} {ck_scale[1]}" if ck_scale is not None else "an unrecorded scale"
            raise EvalError(
                f"weights {str(path)!r} were trained with config {ck_name!r} ({got}), but benchmark "
                f"{benchmark} is at voxel {ev_scale[0]:g} {ev_scale[1]}; pass weights trained at that "
                f"scale, or --config {ck_name} to evaluate them on {benchmark} anyway"
            )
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
                raise EvalError(
                    f"weights {str(choice.path)!r} do not fit config {cfg.name!r}: {str(exc).splitlines()[0]}"
                ) from None
        except ValueError as exc:  # CheckpointMismatchError: weights of another architecture
            raise EvalError(str(exc)) from None
    return model.to(device).eval()

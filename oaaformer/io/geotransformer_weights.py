"""Import official GeoTransformer weights (qinzheng93/GeoTransformer releases) as an OAAFormer checkpoint.

The official checkpoints (``geotransformer-{3dmatch,kitti,modelnet}.pth.tar``) are ``torch.save``d
dicts ``{'model': state_dict, ...}`` of the experiment folders' ``GeoTransformer`` model. With
every OAAFormer module off (no soft matching or overlap detection of paper Sec. 3.2, no
linear transformer of Sec. 3.3) our network is that
model, so the weights map one to one, by name (:data:`KEY_RULES`, nothing positional):

==========================================================  =====================================
official                                                    oaaformer
==========================================================  =====================================
``backbone.encoder{l}_{j}.``                                ``backbone.encoder.{l-1}.{j-1}.``
``backbone.decoder{l}.``                                    ``backbone.decoder.{L-1-l}.`` (L levels)
``.KPConv.``                                                ``.kpconv.``
``.norm.norm.`` / ``.norm_conv.norm.`` (GroupNorm wrapper)  ``.norm.`` / ``.norm_conv.``
``transformer.transformer.layers.{i}.attention.attention.``  ``transformer.layers.{i}.attention.``
``transformer.transformer.layers.{i}.attention.linear|norm``  ``transformer.layers.{i}.linear|norm``
``transformer.transformer.layers.{i}.output.expand|squeeze``  ``transformer.layers.{i}.expand|squeeze``
``transformer.transformer.layers.{i}.output.norm.``         ``transformer.layers.{i}.norm_out.``
``transformer.embedding.embedding.div_term``                dropped (checked: ``10000^(-2i/d)``)
everything else (``transformer.embedding.proj_d|proj_a``,    same name
``transformer.in_proj|out_proj``, ``optimal_transport.alpha``)
==========================================================  =====================================

Kernel points: the official KPConv rotates its kernel disposition by a random angle about z and
adds noise when the layer is built, and saves the result with the weights; ours uses the fixed
table (docs/design.md, Design decisions). The trained weights belong to their own kernel points, so the imported
checkpoint keeps them: its config sets ``backbone.kernel_points = "stored"`` (every KPConv's
``kernel_points`` buffer is then part of the state dict).

Loading is safe: ``torch.load(weights_only=True)`` (no code from the file runs); the official
files hold only tensors, numbers and dicts, so no extra global is allowed.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch

PathLike = str | os.PathLike
PRESETS = ("3dmatch", "kitti", "modelnet")
SOURCE = "qinzheng93/GeoTransformer"
# globals an official checkpoint may need beyond weights_only's defaults: none (the released files
# and the official trainer's snapshots hold tensors, ints and dicts only)
ALLOWED_GLOBALS: tuple[Any, ...] = ()


class GeoTransformerWeightsError(ValueError):
    """An official GeoTransformer checkpoint does not fit (keys, shapes, preset) or cannot be read."""


def _decoder(m: re.Match, num_stages: int) -> str:
    return f"backbone.decoder.{num_stages - 1 - int(m.group(1))}."


# (pattern, replacement) applied in order to every official key; a replacement is a string for
# re.sub or a callable (match, num_stages) -> str. Documented in the module docstring.
KEY_RULES: list[tuple[str, str | Callable[[re.Match, int], str]]] = [
    (r"^backbone\.encoder(\d+)_(\d+)\.", lambda m, L: f"backbone.encoder.{int(m.group(1)) - 1}.{int(m.group(2)) - 1}."),
    (r"^backbone\.decoder(\d+)\.", _decoder),
    (r"\.KPConv\.", ".kpconv."),
    (r"\.norm\.norm\.", ".norm."),
    (r"\.norm_conv\.norm\.", ".norm_conv."),
    (r"^transformer\.transformer\.layers\.(\d+)\.attention\.attention\.", r"transformer.layers.\1.attention."),
    (r"^transformer\.transformer\.layers\.(\d+)\.attention\.(linear|norm)\.", r"transformer.layers.\1.\2."),
    (r"^transformer\.transformer\.layers\.(\d+)\.output\.(expand|squeeze)\.", r"transformer.layers.\1.\2."),
    (r"^transformer\.transformer\.layers\.(\d+)\.output\.norm\.", r"transformer.layers.\1.norm_out."),
]
DROPPED = ("transformer.embedding.embedding.div_term",)


def map_key(key: str, num_stages: int) -> str | None:
    """Our name for the official state-dict key ``key`` (None: the entry is dropped)."""
    if key in DROPPED:
        return None
    for pattern, repl in KEY_RULES:
        if callable(repl):
            key = re.sub(pattern, lambda m, repl=repl: repl(m, num_stages), key)
        else:
            key = re.sub(pattern, repl, key)
    return key


def _num_stages(state: Mapping[str, Any]) -> int:
    levels = {int(m.group(1)) for k in state for m in [re.match(r"backbone\.encoder(\d+)_\d+\.", k)] if m}
    if not levels:
        raise GeoTransformerWeightsError(
            "geotransformer_weights: the state dict has no 'backbone.encoder<l>_<j>.' keys; expected the "
            f"model of an official {SOURCE} experiment"
        )
    return max(levels)


def detect_preset(state: Mapping[str, Any]) -> str:
    """``'3dmatch' | 'kitti' | 'modelnet'`` from the keys and shapes of an official state dict:
    the number of backbone levels (4 / 5 / 3) and the coarse width ``transformer.in_proj``
    (1024 / 2048 / 512)."""
    stages = _num_stages(state)
    w = state.get("transformer.in_proj.weight")
    width = None if w is None else int(w.shape[1])
    table = {4: ("3dmatch", 1024), 5: ("kitti", 2048), 3: ("modelnet", 512)}
    if stages not in table or width != table[stages][1]:
        raise GeoTransformerWeightsError(
            f"detect_preset: a {stages}-level backbone with coarse width {width} matches no official "
            f"experiment (3DMatch: 4 levels / 1024, KITTI: 5 / 2048, ModelNet: 3 / 512); pass the preset"
        )
    return table[stages][0]


def all_off_config(preset: str):
    """The all-modules-off configuration (GeoTransformer) of ``preset``, with the checkpoint's
    own kernel points (``backbone.kernel_points = "stored"``)."""
    from oaaformer.config import load_config

    if preset not in PRESETS:
        raise GeoTransformerWeightsError(f"all_off_config: preset must be one of {PRESETS}, got {preset!r}")
    return load_config(
        preset,
        "model.soft_matching=false",
        "model.overlap_detection=false",
        "model.linear_transformer=false",
        "backbone.kernel_points=stored",
    )


def _check_div_term(value: torch.Tensor, preset: str) -> None:
    d = 2 * value.numel()
    want = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(10000.0) / d))
    if value.shape != want.shape or not torch.allclose(value.float(), want, rtol=1e-6, atol=0):
        raise GeoTransformerWeightsError(
            f"convert_state_dict: transformer.embedding.embedding.div_term is not the sinusoidal "
            f"frequencies 10000^(-2i/d) that the {preset} model computes (d = {d})"
        )


def convert_state_dict(
    state: Mapping[str, Any], preset: str | None = None, cfg=None
) -> tuple[dict[str, torch.Tensor], Any]:
    """Map an official GeoTransformer state dict onto the all-modules-off OAAFormer model.

    Args:
        state: the official ``model`` state dict (``module.`` prefixes are stripped).
        preset: ``3dmatch | kitti | modelnet``; None detects it (:func:`detect_preset`).
        cfg: the target config (default :func:`all_off_config` of the preset).

    Returns:
        ``(our_state_dict, cfg)``; the state dict loads strictly into ``build_model(cfg)``.

    Raises:
        GeoTransformerWeightsError: unknown, missing or extra keys, or shapes that do not fit.
    """
    from oaaformer.models import build_model

    if not isinstance(state, Mapping) or not state:
        raise GeoTransformerWeightsError(
            f"convert_state_dict: state must be a non-empty state dict, got {type(state).__name__}"
        )
    if all(k.startswith("module.") for k in state):
        state = {k[len("module.") :]: v for k, v in state.items()}
    if preset is None:
        preset = detect_preset(state)
    if cfg is None:
        cfg = all_off_config(preset)
    num_stages = cfg.backbone.num_stages
    if _num_stages(state) != num_stages:
        raise GeoTransformerWeightsError(
            f"convert_state_dict: the checkpoint's backbone has {_num_stages(state)} levels, the {preset} "
            f"preset has {num_stages}; pass the right --preset (detected: {_safe_detect(state)})"
        )
    with torch.random.fork_rng(devices=[]):
        target = build_model(cfg).state_dict()
    out: dict[str, torch.Tensor] = {}
    unexpected, mismatched, mismatched_targets = [], [], set()
    for key, value in state.items():
        if key == DROPPED[0]:
            _check_div_term(value, preset)
        new = map_key(key, num_stages)
        if new is None:
            continue
        if new not in target:
            unexpected.append(key)
        elif not isinstance(value, torch.Tensor) or tuple(value.shape) != tuple(target[new].shape):
            shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            mismatched.append(f"{key} -> {new}: checkpoint {shape} vs model {tuple(target[new].shape)}")
            mismatched_targets.add(new)
        else:
            out[new] = value.detach().to(target[new].dtype).clone()
    missing = sorted(set(target) - set(out) - mismatched_targets)
    if unexpected or mismatched or missing:
        parts = []
        for what, items in (
            ("unknown key(s)", unexpected),
            ("shape mismatch(es)", mismatched),
            ("missing key(s)", missing),
        ):
            if items:
                shown = ", ".join(items[:6]) + (f", ... ({len(items) - 6} more)" if len(items) > 6 else "")
                parts.append(f"{len(items)} {what} [{shown}]")
        raise GeoTransformerWeightsError(
            f"convert_state_dict: the checkpoint is not the official {SOURCE} {preset} model "
            f"(detected preset: {_safe_detect(state)}): " + "; ".join(parts)
        )
    return out, cfg


def _safe_detect(state) -> str:
    try:
        return detect_preset(state)
    except GeoTransformerWeightsError:
        return "none"


def read_official_checkpoint(path: PathLike) -> dict[str, Any]:
    """``torch.load(path, weights_only=True)`` of an official checkpoint; returns its ``model``
    state dict (a bare state dict is accepted too)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"read_official_checkpoint: {str(path)!r} does not exist")
    try:
        if ALLOWED_GLOBALS:
            with torch.serialization.safe_globals(list(ALLOWED_GLOBALS)):
                obj = torch.load(path, map_location="cpu", weights_only=True)
        else:
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # UnpicklingError (a global outside the allow-list), corrupt zip, ...
        text = str(exc).strip()
        # torch's refusal names the global further down ("Unsupported global: GLOBAL x.y ...")
        named = [ln.strip() for ln in text.splitlines() if "GLOBAL" in ln or "Unsupported" in ln]
        first = named[0] if named else (text.splitlines()[0] if text else type(exc).__name__)
        raise GeoTransformerWeightsError(
            f"read_official_checkpoint: {str(path)!r} cannot be read safely (torch.load with "
            f"weights_only=True): {first}"
        ) from None
    if isinstance(obj, Mapping) and isinstance(obj.get("model"), Mapping):
        return dict(obj["model"])
    if isinstance(obj, Mapping) and obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        return dict(obj)
    keys = sorted(obj)[:8] if isinstance(obj, Mapping) else type(obj).__name__
    raise GeoTransformerWeightsError(
        f"read_official_checkpoint: {str(path)!r} holds no 'model' state dict "
        f"(got {keys}); expected an official {SOURCE} checkpoint"
    )


def import_geotransformer_weights(
    src: PathLike, dst: PathLike, preset: str | None = None, neighbor_limits: list[int] | None = None
) -> Path:
    """Convert the official checkpoint ``src`` into an OAAFormer checkpoint ``dst`` (the
    all-modules-off config of ``preset``, detected when None), written with
    :func:`oaaformer.io.checkpoint.save_checkpoint`. ``extra["imported_from"]`` records the source
    (file name, sha256, preset, epoch/iteration when stored).

    Returns:
        The path written.
    """
    import hashlib

    from .checkpoint import save_checkpoint

    src = Path(src)
    official = read_official_checkpoint(src)
    state, cfg = convert_state_dict(official, preset)
    if neighbor_limits is not None:
        cfg = dataclasses.replace(
            cfg, backbone=dataclasses.replace(cfg.backbone, neighbor_limits=[int(x) for x in neighbor_limits])
        )
    meta = torch.load(src, map_location="cpu", weights_only=True)
    info = {
        "source": SOURCE,
        "file": src.name,
        "sha256": hashlib.sha256(src.read_bytes()).hexdigest(),
        "preset": cfg.name,
        "key_map": "oaaformer.io.geotransformer_weights.KEY_RULES",
    }
    if isinstance(meta, Mapping):
        for k in ("epoch", "iteration"):
            if isinstance(meta.get(k), (int, float)):
                info[k] = meta[k]
    return save_checkpoint(dst, state, cfg, extra={"imported_from": info})


# ------------------------------------------------------------------ fine-tuning from an import

FRESH_MODULES = ("overlap_head.", "ltm.")  # OAAFormer's own modules (paper Sec. 3.2, 3.3): not in GeoTransformer


def is_geotransformer_import(ckpt: Mapping[str, Any]) -> bool:
    """Whether an OAAFormer checkpoint dict was written by :func:`import_geotransformer_weights`."""
    extra = ckpt.get("extra") if isinstance(ckpt, Mapping) else None
    info = extra.get("imported_from") if isinstance(extra, Mapping) else None
    return isinstance(info, Mapping) and info.get("source") == SOURCE


def init_config(cfg):
    """``cfg`` for a model initialised from imported GeoTransformer weights: the same, with the
    weights' own kernel points (``backbone.kernel_points = "stored"``)."""
    return dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, kernel_points="stored"))


def load_shared_weights(model: torch.nn.Module, ckpt: Mapping[str, Any]) -> list[str]:
    """Load an imported GeoTransformer checkpoint into any OAAFormer model of the same preset
    (built from :func:`init_config`): every shared weight (backbone with its kernel points, coarse
    transformer, Sinkhorn) comes from the checkpoint; the OAAFormer modules (overlap head, linear
    transformer) keep their fresh initialisation.

    Returns:
        The fresh (not loaded) state-dict keys.

    Raises:
        GeoTransformerWeightsError: a checkpoint key the model lacks, a shape that differs, or a
            missing key outside the OAAFormer modules (another preset or architecture).
    """
    state = ckpt["model"] if isinstance(ckpt, Mapping) and isinstance(ckpt.get("model"), Mapping) else ckpt
    own = model.state_dict()
    unexpected = sorted(k for k in state if k not in own)
    mismatched = sorted(
        f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in state
        if k in own and tuple(state[k].shape) != tuple(own[k].shape)
    )
    fresh = sorted(k for k in own if k not in state)
    foreign = [k for k in fresh if not k.startswith(FRESH_MODULES)]
    if unexpected or mismatched or foreign:
        parts = [
            f"{len(v)} {what} [{', '.join(v[:6])}{', ...' if len(v) > 6 else ''}]"
            for what, v in (
                ("key(s) the model lacks", unexpected),
                ("shape mismatch(es)", mismatched),
                ("missing shared key(s)", foreign),
            )
            if v
        ]
        preset = ckpt.get("config_name") if isinstance(ckpt, Mapping) else None
        raise GeoTransformerWeightsError(
            f"load_shared_weights: the imported GeoTransformer weights (preset {preset}) do not fit this model "
            f"(config {getattr(getattr(model, 'cfg', None), 'name', '?')}): "
            + "; ".join(parts)
            + (
                " (kernel points: build the model from init_config(cfg))"
                if any(k.endswith("kernel_points") for k in unexpected)
                else ""
            )
        )
    model.load_state_dict(state, strict=False)
    return fresh

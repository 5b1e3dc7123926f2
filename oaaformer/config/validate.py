"""Value checks of a :class:`~oaaformer.config.schema.Config` (types are checked while building).

Every config that is loaded (presets, YAML files, overrides, the config stored in a checkpoint)
passes through :func:`validate_config`, so a negative voxel size or a zero head count is reported
in one line naming the key, before any model is built or data is read."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

__all__ = ["validate_config"]

# dotted key -> (kind, lower bound): "pos" > 0, "nonneg" >= 0, "int1" int >= 1, "int0" int >= 0
_POSITIVE = (
    "backbone.init_voxel_size",
    "backbone.init_radius",
    "backbone.init_sigma",
    "coarse.sigma_d",
    "coarse.sigma_a",
    "coarse_matching.tau",
    "data.matching_radius",
    "pose.acceptance_radius",
    "pose.ransac_distance",
    "loss.positive_radius",
    "eval.inlier_radius",
    "eval.fmr_threshold",
    "eval.rmse_threshold",
    "eval.rre_threshold",
    "eval.rte_threshold",
)
_POSITIVE_OR_NONE = (
    "pose.lgr_acceptance_radius",
    "pose.fsr.compat_radius",
    "fine.pe_scale",
    "overlap.logit_scale",
    "train.grad_clip",
)
_NONNEGATIVE = (
    "data.augment_noise",
    "data.augment_shift",
    "train.lr",
    "train.weight_decay",
    "pose.fsr.nms_radius",
    "loss.weight_coarse",
    "loss.weight_fine",
    "loss.weight_overlap",
)
_INT_AT_LEAST_1 = (
    "backbone.num_stages",
    "backbone.kernel_size",
    "backbone.input_dim",
    "backbone.init_dim",
    "backbone.output_dim",
    "backbone.group_norm",
    "coarse.input_dim",
    "coarse.hidden_dim",
    "coarse.output_dim",
    "coarse.num_heads",
    "coarse.angle_k",
    "coarse_matching.k_s",
    "coarse_matching.max_coarse",
    "coarse_matching.num_correspondences",
    "coarse_matching.num_targets",
    "coarse_matching.num_points_in_patch",
    "fine.hidden_dim",
    "fine.num_heads",
    "fine.fine_level",
    "point_matching.topk",
    "pose.ransac_n",
    "pose.ransac_iterations",
    "pose.fsr.k",
    "train.batch_size",
    "train.lr_decay_steps",
)
_INT_AT_LEAST_0 = (
    "point_matching.num_iterations",
    "train.epochs",
    "train.num_workers",
    "train.warmup_steps",
    "pose.fsr.refine_steps",
    "pose.lgr_refine_steps",
    "coarse.embedding_scratch_elements",
)
_INT_AT_LEAST_1_OR_NONE = (
    "data.point_limit",
    "train.max_iterations",
    "train.iterations_per_epoch",
    "train.val_max_pairs",
)


def _get(cfg: Any, key: str) -> Any:
    value = cfg
    for part in key.split("."):
        value = getattr(value, part)
    return value


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _check(cfg: Any, keys: Iterable[str], ok, expected: str, allow_none: bool = False) -> None:
    for key in keys:
        value = _get(cfg, key)
        if value is None and allow_none:
            continue
        if not ok(value):
            raise ValueError(f"config: {key} must be {expected}, got {value!r}")


def validate_config(cfg: Any) -> Any:
    """Raise ``ValueError("config: <key> must be <expected>, got <value>")`` for the first value out
    of range; returns ``cfg`` unchanged."""
    _check(cfg, _POSITIVE, lambda v: _number(v) and v > 0, "a positive number")
    _check(cfg, _POSITIVE_OR_NONE, lambda v: _number(v) and v > 0, "a positive number or null", allow_none=True)
    _check(cfg, _NONNEGATIVE, lambda v: _number(v) and v >= 0, "a number >= 0", allow_none=True)
    is_int = lambda v: isinstance(v, int) and not isinstance(v, bool)  # noqa: E731
    _check(cfg, _INT_AT_LEAST_1, lambda v: is_int(v) and v >= 1, "an integer >= 1")
    _check(cfg, _INT_AT_LEAST_0, lambda v: is_int(v) and v >= 0, "an integer >= 0")
    _check(cfg, _INT_AT_LEAST_1_OR_NONE, lambda v: is_int(v) and v >= 1, "an integer >= 1 or null", allow_none=True)
    bb = cfg.backbone
    if not 1 <= cfg.fine.fine_level <= bb.num_stages:
        raise ValueError(
            f"config: fine.fine_level must be in [1, backbone.num_stages={bb.num_stages}], got {cfg.fine.fine_level}"
        )
    if not 0.0 < cfg.pose.fsr.seed_ratio <= 1.0:
        raise ValueError(f"config: pose.fsr.seed_ratio must be in (0, 1], got {cfg.pose.fsr.seed_ratio!r}")
    return cfg

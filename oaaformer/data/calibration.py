"""Neighbour-limit calibration (GeoTransformer's ``calibrate_neighbors_stack_mode``).

Items of the (training) dataset are collated one pair at a time with the histogram bound
``h = ceil(4/3 pi (r/v + 1)^3)`` as limit; the per-query neighbour counts of every level's
``neighbors`` list are accumulated in an ``(L, h)`` histogram until every level has more than
``sample_threshold`` queries. ``limit_l`` is the number of bins whose cumulative count is below
``keep_ratio`` of the level's total. The result can be stored in a JSON file and reused.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .pyramid import build_pyramid, histogram_bound

__all__ = [
    "calibrate_neighbor_limits",
    "ensure_neighbor_limits",
    "limits_from_histogram",
    "neighbor_histogram",
    "calibration_key",
]


def limits_from_histogram(hist: np.ndarray, keep_ratio: float = 0.8) -> list[int]:
    """``hist (L, h)`` counts -> L limits: bins whose cumulative count is < keep_ratio * total."""
    hist = np.asarray(hist)
    cum = np.cumsum(hist, axis=1)
    return [int(x) for x in np.sum(cum < keep_ratio * cum[:, -1:], axis=1)]


def neighbor_histogram(item: dict, backbone) -> np.ndarray:
    """``(L, h) int64`` histogram of per-query neighbour counts of one pair's ``neighbors`` lists
    (counts are capped at ``h``; a count of exactly ``h`` falls outside, as in GeoTr)."""
    h = histogram_bound(backbone.init_voxel_size, backbone.init_radius)
    ref = np.asarray(item["ref_points"], np.float32)
    src = np.asarray(item["src_points"], np.float32)
    pyr = build_pyramid(
        np.concatenate([ref, src]),
        np.array([len(ref), len(src)], np.int64),
        backbone.num_stages,
        backbone.init_voxel_size,
        backbone.init_radius,
        [h] * backbone.num_stages,
        subsample_first_level=backbone.subsample_first_level,
    )
    hists = []
    for nb in pyr["neighbors"]:
        counts = np.sum(nb < nb.shape[0], axis=1)
        hists.append(np.bincount(counts, minlength=h)[:h])
    return np.stack(hists).astype(np.int64)


def calibration_key(dataset, backbone, keep_ratio: float, sample_threshold: int) -> str:
    """Cache key: the dataset's ``calibration_key`` (else class name and length) + backbone geometry."""
    ds = getattr(dataset, "calibration_key", None) or f"{type(dataset).__name__}(len={len(dataset)})"
    return (
        f"{ds}|L={backbone.num_stages}|v={backbone.init_voxel_size!r}|r={backbone.init_radius!r}"
        f"|first={bool(backbone.subsample_first_level)}|keep={keep_ratio!r}|n={int(sample_threshold)}"
    )


def _read_cache(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(
            f"calibrate_neighbor_limits: cache {path} is not valid JSON "
            f"(expected {{key: {{'neighbor_limits': [...]}}}}): {exc}"
        ) from None
    if not isinstance(data, dict):
        raise ValueError(f"calibrate_neighbor_limits: cache {path} expected a JSON object, got {type(data).__name__}")
    return data


def calibrate_neighbor_limits(
    dataset,
    cfg,
    keep_ratio: float = 0.8,
    sample_threshold: int = 2000,
    cache_path: str | Path | None = None,
    max_items: int | None = None,
    verbose: bool = False,
) -> list[int]:
    """Neighbour limits for ``cfg.backbone`` calibrated on ``dataset`` (items in index order).

    Args:
        dataset: indexable dataset of pair dicts (``src_points``, ``ref_points``).
        cfg: config whose ``backbone`` gives L, v, r and ``subsample_first_level``.
        keep_ratio: quantile kept (0.8, GeoTr).
        sample_threshold: stop once every level has more than this many queries (2000, GeoTr).
        cache_path: JSON file; a stored result for the same dataset key and backbone geometry is
            returned without recomputation, a new one is added to the file.
        max_items: stop after this many items even below the threshold (None: the whole set).

    Returns:
        L ints (one per level).
    """
    func = "calibrate_neighbor_limits"
    if not 0 < keep_ratio <= 1:
        raise ValueError(f"{func}: keep_ratio expected a value in (0, 1], got {keep_ratio!r}")
    if len(dataset) == 0:
        raise ValueError(f"{func}: dataset expected at least one item, got an empty dataset")
    bb = cfg.backbone
    key = calibration_key(dataset, bb, keep_ratio, sample_threshold)
    cache_path = Path(cache_path) if cache_path is not None else None
    if cache_path is not None:
        entry = _read_cache(cache_path).get(key)
        if entry is not None:
            limits = [int(x) for x in entry["neighbor_limits"]]
            if len(limits) == bb.num_stages:
                return limits
    h = histogram_bound(bb.init_voxel_size, bb.init_radius)
    hist = np.zeros((bb.num_stages, h), np.int64)
    n_items = 0
    for i in range(len(dataset)):
        if max_items is not None and n_items >= max_items:
            break
        hist += neighbor_histogram(dataset[i], bb)
        n_items += 1
        if hist.sum(axis=1).min() > sample_threshold:
            break
    limits = limits_from_histogram(hist, keep_ratio)
    if verbose:
        print(f"{func}: {limits} from {n_items} items ({key})")
    if cache_path is not None:
        data = _read_cache(cache_path)
        data[key] = {
            "neighbor_limits": limits,
            "items": n_items,
            "queries_per_level": [int(x) for x in hist.sum(axis=1)],
        }
        cache_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache_path.with_name(f"{cache_path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
        tmp.replace(cache_path)
    return limits


def ensure_neighbor_limits(cfg, dataset, cache_path: str | Path | None = None, **kwargs) -> list[int]:
    """Set ``cfg.backbone.neighbor_limits`` by calibration on ``dataset`` when it is None; return it."""
    if cfg.backbone.neighbor_limits is None:
        cfg.backbone.neighbor_limits = calibrate_neighbor_limits(dataset, cfg, cache_path=cache_path, **kwargs)
    return list(cfg.backbone.neighbor_limits)

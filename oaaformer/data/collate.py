"""Stacked-batch collate (docs/design.md, "Batch contract"); runs inside DataLoader workers.

A batch of B pairs stacks the clouds as ``[ref_1..ref_B, src_1..src_B]`` and runs the
input preparation of :mod:`oaaformer.data.pyramid` on the stack, so every neighbour search stays
inside its own cloud.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from .pyramid import build_pyramid, default_neighbor_limits

__all__ = ["collate", "Collate", "resolve_neighbor_limits", "worker_init_fn", "build_dataloader"]

_POINT_KEYS = ("src_points", "ref_points")


def resolve_neighbor_limits(cfg) -> list[int]:
    """``cfg.backbone.neighbor_limits`` (one int per level), or, when None (not calibrated yet),
    the histogram bound per level (:func:`oaaformer.data.pyramid.default_neighbor_limits`).
    Calibrate with :func:`oaaformer.data.calibration.calibrate_neighbor_limits`."""
    bb = cfg.backbone
    if bb.neighbor_limits is not None:
        limits = [int(x) for x in bb.neighbor_limits]
        if len(limits) != bb.num_stages:
            raise ValueError(
                f"collate: cfg.backbone.neighbor_limits expected {bb.num_stages} entries "
                f"(cfg.backbone.num_stages), got {limits}"
            )
        return limits
    return default_neighbor_limits(bb.num_stages, bb.init_voxel_size, bb.init_radius)


MIN_POINTS = 2  # per cloud


def _points(func: str, item: dict, key: str, k: int) -> np.ndarray:
    if not isinstance(item, dict) or key not in item:
        got = sorted(item) if isinstance(item, dict) else type(item).__name__
        raise ValueError(f"{func}: items[{k}] expected a dict with {key!r}, got {got}")
    pts = item[key]
    if isinstance(pts, torch.Tensor):
        pts = pts.detach().cpu().numpy()
    pts = np.asarray(pts)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.dtype.kind not in "fiu":
        raise ValueError(
            f"{func}: items[{k}][{key!r}] expected a (N, 3) float array, got {pts.dtype} array of shape {pts.shape}"
        )
    if len(pts) < MIN_POINTS:  # one point leaves the backbone's neighbourhoods empty
        raise ValueError(f"{func}: items[{k}][{key!r}] expected at least {MIN_POINTS} points, got {len(pts)}")
    return np.ascontiguousarray(pts, dtype=np.float32)


def _transform(func: str, item: dict, k: int) -> np.ndarray:
    T = item["transform"]
    if isinstance(T, torch.Tensor):
        T = T.detach().cpu().numpy()
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{func}: items[{k}]['transform'] expected shape (4, 4), got {T.shape}")
    return T


def collate(items: Sequence[dict[str, Any]], cfg, full_upsampling: bool = True) -> dict[str, Any]:
    """Collate B >= 1 pair items into the model batch.

    Args:
        items: dicts with ``src_points (N,3)``, ``ref_points (M,3)`` (numpy or torch, float) and
            optionally ``transform (4,4)`` (src -> ref); other keys are passed through in ``meta``.
        cfg: a :class:`oaaformer.config.Config` (uses ``cfg.backbone``: num_stages,
            init_voxel_size, init_radius, neighbor_limits, subsample_first_level).
        full_upsampling: every level and column of ``upsampling`` (GeoTransformer's layout);
            False: only what the model's decoder reads (the nearest point of the levels down
            to ``cfg.fine.fine_level``; see :func:`~oaaformer.data.pyramid.build_pyramid`),
            the same result for the model at less preparation time.

    Returns:
        ``points`` / ``lengths`` / ``neighbors`` (L lists), ``subsampling`` / ``upsampling``
        (L-1 lists) as torch tensors (float32 points, int64 indices), ``features (n_0,1)`` ones,
        ``transform (B,4,4) float32`` when every item has one, ``batch_size`` B and ``meta``
        (list of B dicts of the remaining keys).
    """
    func = "collate"
    if isinstance(items, dict):
        items = [items]
    items = list(items)
    if not items:
        raise ValueError(f"{func}: items expected at least one pair, got an empty sequence")
    refs = [_points(func, it, "ref_points", k) for k, it in enumerate(items)]
    srcs = [_points(func, it, "src_points", k) for k, it in enumerate(items)]
    clouds = refs + srcs  # [ref_1..ref_B, src_1..src_B]
    points = np.concatenate(clouds, axis=0)
    lengths = np.asarray([len(c) for c in clouds], dtype=np.int64)
    bb = cfg.backbone
    pyr = build_pyramid(
        points,
        lengths,
        bb.num_stages,
        bb.init_voxel_size,
        bb.init_radius,
        resolve_neighbor_limits(cfg),
        subsample_first_level=bb.subsample_first_level,
        decoder_levels=None if full_upsampling else range(int(cfg.fine.fine_level) - 1, bb.num_stages - 1),
    )

    def _t(arrays):
        return [torch.from_numpy(np.ascontiguousarray(a)) for a in arrays]

    batch: dict[str, Any] = {
        key: _t(pyr[key]) for key in ("points", "lengths", "neighbors", "subsampling", "upsampling")
    }
    batch["features"] = torch.ones((len(pyr["points"][0]), 1), dtype=torch.float32)
    if all("transform" in it and it["transform"] is not None for it in items):
        batch["transform"] = torch.from_numpy(
            np.stack([_transform(func, it, k) for k, it in enumerate(items)]).astype(np.float32)
        )
    batch["batch_size"] = len(items)
    batch["meta"] = [{k: v for k, v in it.items() if k not in _POINT_KEYS and k != "transform"} for it in items]
    return batch


class Collate:
    """Picklable ``collate_fn`` for a ``DataLoader`` (works with ``num_workers > 0``)."""

    def __init__(self, cfg, full_upsampling: bool = True):
        self.cfg, self.full_upsampling = cfg, full_upsampling

    def __call__(self, items):
        return collate(items, self.cfg, self.full_upsampling)


def worker_init_fn(worker_id: int) -> None:
    """One compute thread per DataLoader worker: the workers already run in parallel, and nested
    OpenMP/torch threads would oversubscribe the cores."""
    torch.set_num_threads(1)
    try:
        from oaaformer.ops import set_num_threads

        set_num_threads(1)
    except ImportError:  # pragma: no cover - ops without the thread control
        pass


def build_dataloader(
    dataset, cfg, batch_size: int | None = None, shuffle: bool = False, num_workers: int | None = None, **kwargs
) -> torch.utils.data.DataLoader:
    """A ``DataLoader`` yielding collated batches (``batch_size``/``num_workers`` default to
    ``cfg.train``); extra keyword arguments go to the ``DataLoader``."""
    batch_size = cfg.train.batch_size if batch_size is None else batch_size
    num_workers = cfg.train.num_workers if num_workers is None else num_workers
    if num_workers > 0:
        kwargs.setdefault("worker_init_fn", worker_init_fn)
        kwargs.setdefault("persistent_workers", False)
    return torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=shuffle, num_workers=num_workers, collate_fn=Collate(cfg), **kwargs
    )

"""Datasets, file formats, augmentation and the stacked-batch input preparation.

- ``collate(items, cfg)``: the model batch (docs/design.md, Batch contract); ``Collate(cfg)``
  is the picklable ``collate_fn``; ``build_dataloader(dataset, cfg, ...)``.
- ``build_pyramid(points, lengths, ...)``: the multi-level input preparation.
- ``calibrate_neighbor_limits(dataset, cfg, ...)``: neighbour limits per level.
- Datasets (torch ``Dataset``, one pair per item): ``ThreeDMatch``, ``KittiOdometry``,
  ``ModelNet``, ``SyntheticPairs``, ``FragmentCrops`` (training pairs cut from real fragments);
  ``build_dataset(cfg, split, root=None)``.

Dataset names are imported lazily, so importing :mod:`oaaformer.data` stays cheap and works before
every submodule exists (e.g. ``SyntheticPairs`` raises ImportError until synthetic.py lands).
"""

from __future__ import annotations

import importlib

# Imported eagerly: the function ``collate`` shares its name with the submodule ``collate.py``, and
# a later ``import oaaformer.data.collate`` must not leave the module where the function belongs.
from .collate import Collate, build_dataloader, collate, resolve_neighbor_limits, worker_init_fn
from .pyramid import build_pyramid, default_neighbor_limits, histogram_bound

_LAZY = {
    "calibrate_neighbor_limits": "calibration",
    "ensure_neighbor_limits": "calibration",
    "ThreeDMatch": "threedmatch",
    "KittiOdometry": "kitti",
    "ModelNet": "modelnet",
    "SyntheticPairs": "synthetic",
    "synthetic_eval_set": "synthetic",
    "build_dataset": "factory",
    "FragmentCrops": "fragment_crops",
    "fragments_in": "fragment_crops",
}

__all__ = sorted(_LAZY) + [
    "collate",
    "Collate",
    "build_dataloader",
    "worker_init_fn",
    "resolve_neighbor_limits",
    "build_pyramid",
    "default_neighbor_limits",
    "histogram_bound",
]


def __getattr__(name: str):
    if name in _LAZY:
        try:
            module = importlib.import_module(f"{__name__}.{_LAZY[name]}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{_LAZY[name]}":
                raise
            raise ImportError(
                f"oaaformer.data.{name} is not available yet: module oaaformer/data/{_LAZY[name]}.py does not exist"
            ) from None
        value = getattr(module, name)
        globals()[name] = value
        return value
    if name in (
        "formats",
        "augmentation",
        "pyramid",
        "calibration",
        "threedmatch",
        "kitti",
        "modelnet",
        "synthetic",
        "factory",
    ):
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module 'oaaformer.data' has no attribute {name!r}")

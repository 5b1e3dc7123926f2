"""Neighbour-limit calibration for training runs (datasets come from oaaformer.data.build_dataset)."""

from __future__ import annotations

import json
from pathlib import Path

from ..config import Config, config_from_dict, config_to_dict
from .distributed import DistInfo, barrier


def calibrated_config(cfg: Config, data_root: str | None, run_dir: Path, dist_info: DistInfo) -> Config:
    """Return ``cfg`` with ``backbone.neighbor_limits`` calibrated once on the training set.

    The main rank calibrates and stores the limits in ``<run>/neighbor_limits.json``; other ranks
    wait and read that file, so every rank builds the same batches.
    """
    from ..data import build_dataset, calibrate_neighbor_limits
    from ..io.atomic import atomic_write

    path = Path(run_dir) / "neighbor_limits.json"
    if dist_info.is_main and not path.is_file():
        limits = calibrate_neighbor_limits(build_dataset(cfg, "train", root=data_root), cfg)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path, "w") as f:
            f.write(json.dumps({"neighbor_limits": [int(x) for x in limits], "config": cfg.name}))
    barrier(dist_info)
    limits = json.loads(path.read_text())["neighbor_limits"]
    data = config_to_dict(cfg)
    data["backbone"]["neighbor_limits"] = limits
    return config_from_dict(data)

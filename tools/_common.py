"""Helpers shared by the benchmark and evaluation scripts in tools/ (run as ``python tools/X.py``,
so this folder is on ``sys.path``): the sample-data location, real 3DMatch pairs, machine facts."""
from __future__ import annotations

import json
import os
import platform
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


def data_root() -> Path:
    """``$OAAFORMER_DATA`` if set, else ``../shared/data`` next to the repository (may not exist)."""
    env = os.environ.get("OAAFORMER_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


def read_real_pair(folder: Path) -> dict:
    """A real pair folder (``gt.json`` + two fragments, .pth or .ply): ``src_points (N,3)`` and
    ``ref_points (M,3)`` float64 (source = ``gt["source"]``), ``transform (4,4)`` float64
    (``T_source_to_target``, verbatim), ``gt`` (the parsed json) and ``name``."""
    from oaaformer.io import read_points
    folder = Path(folder)
    gt = json.loads((folder / "gt.json").read_text())
    return {"src_points": np.asarray(read_points(folder / gt["source"]["file"]), np.float64),
            "ref_points": np.asarray(read_points(folder / gt["target"]["file"]), np.float64),
            "transform": np.asarray(gt["T_source_to_target"], np.float64), "gt": gt, "name": folder.name}


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo (else ``platform.processor()``)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "cpu"


def cuda_sync(device) -> None:
    """Wait for queued CUDA work so that wall-clock timings cover it (no-op on CPU)."""
    import torch
    if device.type == "cuda":
        torch.cuda.synchronize(device)

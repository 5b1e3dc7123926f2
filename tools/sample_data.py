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


def real_pairs(root: Path | None = None, names=None):
    """Yield :func:`read_real_pair` of every pair folder (one holding ``gt.json``) under
    ``<root>/3dmatch/pairs`` (``root`` defaults to :func:`data_root`), sorted by name; only the
    folders in ``names`` if given. Nothing when the folder is absent."""
    pairs = Path(root if root is not None else data_root()) / "3dmatch" / "pairs"
    if not pairs.is_dir():
        return
    for d in sorted(pairs.iterdir()):
        if (d / "gt.json").is_file() and (not names or d.name in names):
            yield read_real_pair(d)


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


def json_from_subprocess(argv) -> dict:
    """Run ``python argv...`` in a fresh process and parse the JSON of its last output line (CPU
    benchmarks: a clean resident-set high-water mark per case)."""
    import subprocess
    import sys
    lines = subprocess.run([sys.executable, *map(str, argv)], check=True, capture_output=True,
                           text=True).stdout.strip().splitlines()
    return json.loads(lines[-1])


def peak_rss_mib() -> float:
    """This process's resident-set high-water mark (MiB; Linux reports KiB)."""
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def device_label(device) -> str:
    """``NVIDIA H200`` / ``<CPU model>, N threads`` for a benchmark's header."""
    import torch
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"{cpu_name()}, {torch.get_num_threads()} threads"


def side_by_side(script, device, cases: dict, methods, child_args, measure_here):
    """Yield ``(case name, method label, row)`` for every case x ``(method, label)``. On the CPU each
    runs in a fresh process (``script --device cpu *child_args --one METHOD *case``, which prints
    the row as JSON), so that peak memory is per case; elsewhere ``measure_here(method, *case)``."""
    import torch
    for name, case in cases.items():
        for method, label in methods:
            if device.type == "cpu":
                row = json_from_subprocess([script, "--device", "cpu", *child_args, "--one", method, *case])
            else:
                row = measure_here(method, *case)
                torch.cuda.empty_cache()
            yield name, label, row

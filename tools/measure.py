"""Measurement helpers of the benchmark scripts in tools/ (run as ``python tools/X.py``, so this
folder is on ``sys.path``): machine facts, CUDA synchronisation, peak memory, fresh-process runs."""

from __future__ import annotations

import json
import platform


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

    lines = (
        subprocess.run([sys.executable, *map(str, argv)], check=True, capture_output=True, text=True)
        .stdout.strip()
        .splitlines()
    )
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

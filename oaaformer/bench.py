"""``oaaformer bench``: a short built-in benchmark of this installation, no data needed.

Two sections, each printed as a table of medians over ``repeats`` timed runs after one warm-up:

- **ops**: the C++ neighbourhood ops (grid subsampling, radius and kNN search) on a synthetic
  indoor-like scene of ``points`` points (box surfaces in an 8 x 8 x 3 m room, 2 mm noise),
  the searches on the scene subsampled at 2.5 cm, each cloud queried against itself;
- **model**: the network forward by stage (input preparation, backbone, coarse, fine,
  estimator) on a built-in synthetic pair: ``objects`` (the demo's object pair, 717 points per
  cloud, the bundled demo weights) or ``scenes`` (a 3DMatch-scale synthetic room pair, the
  bundled ``scenes`` weights).

Times are wall-clock milliseconds (CUDA work synchronised). The peers and the real-data
benchmarks are ``tools/bench_ops.py`` and ``tools/bench_model.py`` (docs/guide/tools.md).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = [
    "synthetic_scene",
    "interleaved_medians",
    "bench_ops",
    "bench_model",
    "format_table",
    "run_bench",
    "PAIRS",
    "SECTIONS",
]

RADIUS, MAX_NEIGHBORS, K, VOXEL = 0.0625, 40, 16, 0.025  # the 3DMatch preset's first level
PAIRS = ("objects", "scenes")
SECTIONS = ("ops", "model")
STAGES = ("input", "backbone", "coarse", "fine", "estimator")


def synthetic_scene(n: int = 1_000_000, seed: int = 0) -> np.ndarray:
    """``(n, 3)`` float32 points on the faces of 60 random boxes in an 8 x 8 x 3 m room."""
    rng = np.random.default_rng(seed)
    lo = rng.uniform([0, 0, 0], [7, 7, 2], (60, 3))
    size = rng.uniform(0.3, 2.0, (60, 3))
    hi = np.minimum(lo + size, [8, 8, 3])
    box = rng.integers(0, 60, n)
    face = rng.integers(0, 6, n)
    u = rng.random((n, 3))
    p = lo[box] + u * (hi[box] - lo[box])
    axis, side = face % 3, face // 3
    p[np.arange(n), axis] = np.where(side == 1, hi[box, axis], lo[box, axis])
    p += rng.normal(0, 0.002, p.shape)
    return p.astype(np.float32)


def interleaved_medians(impls: Sequence[tuple[str, Callable[[], Any]]], repeats: int) -> list[tuple[str, float]]:
    """Median wall time (ms) per implementation, timed round-robin (one call of each per round)
    so that load from other processes on the machine hits every implementation alike."""
    for _, fn in impls:
        fn()  # warm-up (allocators, thread pools, lazy imports)
    times: dict[str, list[float]] = {name: [] for name, _ in impls}
    for _ in range(repeats):
        for name, fn in impls:
            t0 = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t0) * 1e3)
    return [(name, statistics.median(times[name])) for name, _ in impls]


def bench_ops(points: int = 200_000, repeats: int = 5) -> dict[str, Any]:
    """Median times of the C++ ops on :func:`synthetic_scene` (``points`` points).

    Returns:
        ``{"rows": [(op, ms), ...], "points": n, "subsampled": m, "threads": t}``.
    """
    from . import ops

    raw = synthetic_scene(points)
    n_raw = np.array([len(raw)], np.int64)
    pts = np.asarray(ops.grid_subsample(raw, n_raw, VOXEL)[0])
    lens = np.array([len(pts)], np.int64)
    rows = interleaved_medians(
        [
            (f"grid_subsample ({len(raw)} points, v={VOXEL})", lambda: ops.grid_subsample(raw, n_raw, VOXEL)),
            (
                f"radius_neighbors ({len(pts)} points, r={RADIUS}, max {MAX_NEIGHBORS})",
                lambda: ops.radius_neighbors(pts, pts, lens, lens, RADIUS, MAX_NEIGHBORS),
            ),
            (f"knn ({len(pts)} points, k={K})", lambda: ops.knn(pts, pts, K)),
        ],
        repeats,
    )
    return {"rows": rows, "points": int(len(raw)), "subsampled": int(len(pts)), "threads": ops.get_num_threads()}


def _pair(name: str) -> dict[str, np.ndarray]:
    if name == "objects":
        from .demo import demo_pair

        return demo_pair(0)
    from .data import SyntheticPairs

    item = SyntheticPairs(kind="scenes", num_pairs=1, seed=0, split="test")[0]
    return {k: np.asarray(item[k], dtype=np.float64) for k in ("src_points", "ref_points", "transform")}


def bench_model(
    pair: str = "objects", weights: str | None = None, device=None, repeats: int = 5, estimator: str | None = None
) -> dict[str, Any]:
    """Median time per stage of the network forward (eval mode, estimate included) on a built-in pair.

    Args:
        pair: ``"objects"`` or ``"scenes"`` (see the module docstring).
        weights: default: the demo's weights for ``objects``, the bundled ``scenes`` weights for
            ``scenes`` (``"untrained"`` where none is installed).
        device: ``"cpu"``, ``"cuda"`` or None (CUDA when available).
        estimator: pose estimator; default: the model config's ``pose.method``.

    Returns:
        ``{"rows": [(stage, ms), ...], "pair": ..., "weights": ..., "points": (n_src, n_ref),
        "correspondences": K, "device": ..., "estimator": ...}``.
    """
    import torch

    from .data import collate
    from .pretrained import BUNDLED, DEMO_WEIGHTS, UNTRAINED, bundled_weights, demo_weights_name, load_model

    if pair not in PAIRS:
        raise ValueError(f"bench_model: pair must be one of {', '.join(PAIRS)}, got {pair!r}")
    if weights is None:
        weights = (
            demo_weights_name() if pair == "objects" else ("scenes" if "scenes" in bundled_weights() else UNTRAINED)
        )
    config = None if weights != UNTRAINED else (BUNDLED[DEMO_WEIGHTS] if pair == "objects" else "synthetic-scenes")
    model = load_model(weights, config=config, device=device)
    dev = next(model.parameters()).device
    cfg = model.cfg
    method = estimator or cfg.pose.method
    data = _pair(pair)
    item = {"src_points": data["src_points"].astype(np.float32), "ref_points": data["ref_points"].astype(np.float32)}
    times: dict[str, list[float]] = {s: [] for s in STAGES}
    totals: list[float] = []
    out: dict[str, Any] = {}
    model.profile_stages = True
    try:
        for r in range(repeats + 1):
            t0 = time.perf_counter()
            batch = collate([item], cfg, full_upsampling=False)
            t_in = time.perf_counter() - t0
            model.stage_stats = {}
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            t1 = time.perf_counter()
            with torch.inference_mode():
                out = model(batch, compute_gt=False, estimate=True, method=method)
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            t_total = time.perf_counter() - t1
            if r == 0:
                continue  # warm-up
            times["input"].append(t_in * 1e3)
            for s in STAGES[1:]:
                times[s].append(model.stage_stats.get(s, {}).get("time_s", float("nan")) * 1e3)
            totals.append(t_total * 1e3)
    finally:
        model.profile_stages = False
        model.stage_stats = {}
    rows = [(s, statistics.median(times[s])) for s in STAGES]
    rows.append(("forward total (without input)", statistics.median(totals)))
    return {
        "rows": rows,
        "pair": pair,
        "weights": model.oaaformer_info.weights,
        "trained": model.oaaformer_info.trained,
        "points": (len(item["src_points"]), len(item["ref_points"])),
        "correspondences": int(out["corr_scores"].shape[0]),
        "device": str(dev),
        "estimator": method,
        "config": cfg.name,
    }


def format_table(title: str, rows: Sequence[tuple[str, float]], unit: str = "ms") -> str:
    """A markdown table ``| title | median (unit) |``."""
    width = max(len(title), *(len(name) for name, _ in rows))
    lines = [f"| {title:<{width}} | median ({unit}) |", f"|{'-' * (width + 2)}|---:|"]
    lines += [f"| {name:<{width}} | {value:.2f} |" for name, value in rows]
    return "\n".join(lines)


def run_bench(
    sections: Sequence[str] = SECTIONS,
    repeats: int = 5,
    points: int = 200_000,
    pair: str = "objects",
    weights: str | None = None,
    device=None,
    estimator: str | None = None,
) -> dict[str, Any]:
    """Run the chosen sections; returns ``{"ops": ..., "model": ...}`` (see :func:`bench_ops`,
    :func:`bench_model`) plus ``"report"``, the printable text."""
    import os
    import platform

    import torch

    from . import __version__

    result: dict[str, Any] = {}
    head = (
        f"oaaformer {__version__} bench: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"torch {torch.__version__} ({torch.get_num_threads()} threads), median of {repeats} runs"
    )
    parts = [head]
    if "ops" in sections:
        ops = result["ops"] = bench_ops(points, repeats)
        parts.append(
            f"\nC++ ops ({ops['threads']} threads), synthetic scene of {ops['points']} points "
            f"({ops['subsampled']} after the {VOXEL} grid):\n"
        )
        parts.append(format_table("op", ops["rows"]))
    if "model" in sections:
        m = result["model"] = bench_model(pair, weights, device, repeats, estimator)
        label = "" if m["trained"] else " [UNTRAINED: random weights]"
        parts.append(
            f"\nnetwork forward on the built-in {m['pair']} pair ({m['points'][0]} + {m['points'][1]} "
            f"points), weights {m['weights']}{label} (config {m['config']}), estimator {m['estimator']}, "
            f"device {m['device']}; {m['correspondences']} correspondences:\n"
        )
        parts.append(format_table("stage", m["rows"]))
    result["report"] = "\n".join(parts)
    return result

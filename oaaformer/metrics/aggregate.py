"""Per-scene then mean-over-scenes reporting (3DMatch protocol), and recall per band of
ground-truth overlap."""

from __future__ import annotations

from collections.abc import Hashable, Sequence

import numpy as np


def per_scene_mean(values: Sequence[float], scenes: Sequence[Hashable]) -> dict[str, object]:
    """Mean of ``values`` within each scene, then the mean over scenes.

    NaN values are ignored inside a scene (a scene whose values are all NaN is NaN and is left
    out of the overall mean).

    Returns:
        ``{"mean": float, "per_scene": {scene: float}, "pooled": float}``; ``pooled`` is the plain
        mean over all values (for reference; not the protocol value).
    """
    vals = np.asarray(list(values), dtype=np.float64)
    scenes = list(scenes)
    if len(scenes) != len(vals):
        raise ValueError(
            f"per_scene_mean: values and scenes expected the same length, got {len(vals)} and {len(scenes)}"
        )
    per: dict = {}
    for s in dict.fromkeys(scenes):  # first-appearance order
        v = vals[[i for i, x in enumerate(scenes) if x == s]]
        v = v[~np.isnan(v)]
        per[s] = float(v.mean()) if v.size else float("nan")
    finite = [v for v in per.values() if not np.isnan(v)]
    good = vals[~np.isnan(vals)]
    return {
        "mean": float(np.mean(finite)) if finite else float("nan"),
        "per_scene": per,
        "pooled": float(good.mean()) if good.size else float("nan"),
    }


# Bands of ground-truth overlap: 3DLoMatch is 10-30 %, 3DMatch above 30 %.
OVERLAP_BANDS = (0.0, 0.1, 0.2, 0.3, 0.5, 1.0)


def recall_by_overlap(
    overlaps: Sequence[float], successes: Sequence[float], edges: Sequence[float] = OVERLAP_BANDS
) -> list[dict[str, float]]:
    """Registration recall per band of ground-truth overlap.

    Args:
        overlaps: ``(N,)`` GT overlap of each pair in [0, 1]; NaN pairs are left out.
        successes: ``(N,)`` 1 for a registered pair, else 0.
        edges: increasing band edges; bands are ``[low, high)``, the last one closed.
    Returns:
        One ``{"low", "high", "pairs", "rr"}`` per non-empty band, in order.
    """
    ov = np.asarray(list(overlaps), dtype=np.float64)
    ok = np.asarray(list(successes), dtype=np.float64)
    edges = [float(e) for e in edges]
    if len(ov) != len(ok):
        raise ValueError(
            f"recall_by_overlap: overlaps and successes expected the same length, got {len(ov)} and {len(ok)}"
        )
    if len(edges) < 2 or any(b <= a for a, b in zip(edges[:-1], edges[1:])):
        raise ValueError(f"recall_by_overlap: edges expected at least 2 increasing values, got {edges}")
    bands = []
    for k, (low, high) in enumerate(zip(edges[:-1], edges[1:])):
        last = k == len(edges) - 2
        inside = (ov >= low) & ((ov <= high) if last else (ov < high))
        if inside.any():
            bands.append({"low": low, "high": high, "pairs": int(inside.sum()), "rr": float(np.mean(ok[inside] > 0.5))})
    return bands

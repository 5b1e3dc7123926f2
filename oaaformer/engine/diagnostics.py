"""Training-time health checks that the losses do not show.

A coarse-feature collapse (every superpoint of both clouds mapped to nearly the same L2-normalised
feature) leaves the circle loss near a plateau that looks like slow progress, while coarse matching
is already random. Runs reach that state after a few hundred steps at a learning rate above
GeoTransformer's 1e-4 without a warm-up: per-dimension spread 1e-4, against ~0.02-0.05 at
initialisation and ~0.1-0.2 for a model that registers. It starts in the first steps without a
learning-rate warm-up (the cross-attention turns uniform; docs/guide/training.md, "Warm-up and the
coarse-feature collapse").
"""

from __future__ import annotations

from typing import Any

import torch

__all__ = ["COLLAPSE_SPREAD", "coarse_feature_spread", "collapse_message"]

COLLAPSE_SPREAD = 1e-3  # below this per-dimension spread the coarse features carry no geometry


@torch.no_grad()
def coarse_feature_spread(out: dict[str, Any]) -> torch.Tensor | None:
    """Mean over the batch's clouds of the per-dimension std of their coarse features
    (``ref_feats_c`` / ``src_feats_c``, ``(a, d)`` L2-normalised); 0-d float tensor, or None when
    no cloud has two superpoints."""
    pairs = out["pairs"] if "pairs" in out else [out]
    spreads = [
        f.float().std(dim=0).mean() for p in pairs for f in (p["ref_feats_c"], p["src_feats_c"]) if f.shape[0] >= 2
    ]
    return torch.stack(spreads).mean() if spreads else None


def collapse_message(spread: float, lr: float, warmup_steps: int = 0) -> str | None:
    """A warning when ``spread`` says the coarse features have collapsed, else None. The fix it
    names: a warm-up first (a 100-step warm-up keeps a 4x lr alive), else a lower lr."""
    if spread >= COLLAPSE_SPREAD:
        return None
    fix = (
        f"restart it with an lr warm-up (train.warmup_steps=100; now {warmup_steps})"
        if warmup_steps <= 0
        else f"restart it with a longer warm-up (train.warmup_steps, now {warmup_steps}) or a lower train.lr"
    )
    return (
        f"coarse features have collapsed (per-dimension spread {spread:.2e} < {COLLAPSE_SPREAD:g}): "
        f"every superpoint gets nearly the same feature, so coarse matching is random and the run will "
        f"not recover; {fix} (train.lr now {lr:.1e}; the presets' 1e-4)"
    )

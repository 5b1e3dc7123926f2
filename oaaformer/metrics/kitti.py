"""KITTI odometry registration metrics: RR with RRE < 5° and RTE < 2 m; RRE and RTE
averaged over the successful pairs only; RTE reported in centimetres."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np


def kitti_success(rre_deg: float, rte_m: float, rre_threshold: float = 5.0, rte_threshold: float = 2.0) -> bool:
    """One pair's RR indicator: ``RRE < rre_threshold`` (degrees) and ``RTE < rte_threshold`` (m)."""
    return bool(rre_deg < rre_threshold and rte_m < rte_threshold)


def kitti_metrics(
    rre_deg: Iterable[float], rte_m: Iterable[float], rre_threshold: float = 5.0, rte_threshold: float = 2.0
) -> dict[str, float]:
    """KITTI table row from per-pair errors.

    Args:
        rre_deg: per-pair RRE in degrees, ``(P,)``.
        rte_m: per-pair RTE in metres, ``(P,)``.
    Returns:
        ``{"rr": fraction successful, "rre": mean RRE (deg) over successes,
        "rte_cm": mean RTE (cm) over successes, "num_pairs": P, "num_success": S}``
        (means are NaN when nothing succeeds).
    """
    rre = np.asarray(list(rre_deg), dtype=np.float64)
    rte = np.asarray(list(rte_m), dtype=np.float64)
    if rre.shape != rte.shape or rre.ndim != 1:
        raise ValueError(
            f"kitti_metrics: rre_deg and rte_m expected equal-length 1-D sequences, "
            f"got shapes {rre.shape} and {rte.shape}"
        )
    ok = (rre < rre_threshold) & (rte < rte_threshold)
    n_ok = int(ok.sum())
    return {
        "rr": float(ok.mean()) if rre.size else float("nan"),
        "rre": float(rre[ok].mean()) if n_ok else float("nan"),
        "rte_cm": float(rte[ok].mean() * 100.0) if n_ok else float("nan"),
        "num_pairs": int(rre.size),
        "num_success": n_ok,
    }

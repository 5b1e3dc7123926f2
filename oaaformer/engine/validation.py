"""Per-pair validation metrics during training (IR, FMR, RRE, RTE, RR) from model outputs."""

from __future__ import annotations

import numpy as np

from ..metrics import feature_matching_recall, inlier_ratio, transform_errors


def _pairs(out: dict) -> list[dict]:
    return out["pairs"] if "pairs" in out else [out]


def pair_metrics(out: dict, batch: dict, cfg) -> dict[str, float]:
    """Metrics of the first pair of a validation batch (validation batches hold one pair).

    RR here is the generic RRE/RTE criterion of ``cfg.eval`` (the info-matrix protocol needs
    benchmark files and is computed by ``python -m oaaformer.eval``).
    """
    pair = _pairs(out)[0]
    T_gt = batch["transform"][0].detach().double().cpu().numpy()
    T_est = pair["transform"].detach().double().cpu().numpy()
    src = pair["src_corr_points"].detach().float().cpu().numpy()
    ref = pair["ref_corr_points"].detach().float().cpu().numpy()
    ir = inlier_ratio(src, ref, T_gt, radius=cfg.eval.inlier_radius) if len(src) else 0.0
    rre, rte = transform_errors(T_est, T_gt)
    rr = float(rre < cfg.eval.rre_threshold and rte < cfg.eval.rte_threshold)
    return {"IR": float(ir), "RRE": float(rre), "RTE": float(rte), "RR": rr, "num_corr": float(len(src))}


def summarize(records: list[dict[str, float]]) -> dict[str, float]:
    if not records:
        return {}
    keys = sorted(set().union(*records))
    summary = {k: float(np.mean([r[k] for r in records if k in r])) for k in keys}
    summary["FMR"] = float(feature_matching_recall([r["IR"] for r in records], 0.05))
    return summary


__all__ = ["pair_metrics", "summarize"]

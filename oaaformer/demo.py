"""The built-in demo: register a synthetic object pair with the bundled weights and compare the
estimate with its ground truth (``oaaformer demo``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from .errors import RegistrationInputError
from .pretrained import BUNDLED, DEMO_WEIGHTS, UNTRAINED, demo_weights_name, load_model

__all__ = ["demo_pair", "run_demo"]


def demo_pair(seed: int = 0) -> dict[str, Any]:
    """The built-in synthetic object pair ``seed``: item ``seed`` of the fixed ``synthetic`` test
    benchmark (:func:`oaaformer.data.synthetic.benchmark_dataset`; ModelNet protocol, 70 % partial
    overlap, unit-sphere object units). Returns ``src_points``, ``ref_points`` ``(717, 3)`` and
    ``transform`` ``(4, 4)`` (src -> ref) as numpy arrays."""
    from .data.synthetic import benchmark_dataset

    ds = benchmark_dataset("synthetic")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < len(ds):
        raise RegistrationInputError(f"demo: seed must be an int in [0, {len(ds)}), got {seed!r}")
    item = ds[int(seed)]
    return {k: np.asarray(item[k], dtype=np.float64) for k in ("src_points", "ref_points", "transform")}


def run_demo(seed: int = 0, estimator: str = "fsr", device="cpu", weights=None) -> dict[str, Any]:
    """The ``oaaformer demo``: register a built-in pair, compare with its ground truth.

    Uses :func:`oaaformer.pretrained.demo_weights_name` (bundled ``'objects'``, else
    ``'objects-tiny'``, else an UNTRAINED model of the ``objects`` config with a warning). Returns
    ``result``, ``src``, ``ref``, ``gt_transform``, ``metrics`` (``rre`` degrees, ``rte``,
    ``registered`` by the config's RR thresholds) and ``inlier_radius``.
    """
    from .metrics import transform_errors

    if weights is None:
        weights = demo_weights_name()
    model = load_model(weights, config=None if weights != UNTRAINED else BUNDLED[DEMO_WEIGHTS], device=device)
    pair = demo_pair(seed)
    from .api import register  # api re-exports this module's functions

    res = register(pair["src_points"], pair["ref_points"], estimator=estimator, model=model)
    rre, rte = transform_errors(res.transform, pair["transform"])
    ev = model.cfg.eval
    metrics = {
        "rre": rre,
        "rte": rte,
        "rre_threshold": ev.rre_threshold,
        "rte_threshold": ev.rte_threshold,
        "registered": bool(rre < ev.rre_threshold and rte < ev.rte_threshold),
    }
    return {
        "result": res,
        "src": pair["src_points"],
        "ref": pair["ref_points"],
        "gt_transform": pair["transform"],
        "metrics": metrics,
        "inlier_radius": float(model.cfg.eval.inlier_radius),
    }

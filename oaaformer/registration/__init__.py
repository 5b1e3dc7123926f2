"""Robust pose estimation from putative correspondences (paper Section 3.4 and the baselines).

- :func:`fsr` — OAAFormer's FSR (C++, batched over seeds, OpenMP): the fast robust estimator.
- :func:`ransac` — Open3D RANSAC baseline (optionally with its correspondence checkers).
- :func:`weighted_svd` — weighted Kabsch in float64 (C++); :func:`weighted_svd_torch` — the
  batched differentiable torch version used inside the network.
- :func:`lgr` — GeoTransformer's local-to-global registration (torch).
- :func:`fpfh_correspondences` — FPFH + mutual nearest neighbours (no learned model needed).
- :func:`estimate_transform` — dispatch by ``cfg.pose.method``.

Every estimator returns a :class:`RegistrationResult` (LGR and the SVDs return transforms);
transforms map source onto reference: ``ref ~= src @ R.T + t``.
"""

from .estimate import ESTIMATORS, estimate_transform
from .fpfh import fpfh_correspondences, fpfh_features
from .fsr import fsr
from .lgr import lgr
from .ransac import ransac
from .result import RegistrationResult
from .svd import weighted_svd, weighted_svd_torch

__all__ = [
    "RegistrationResult",
    "fsr",
    "ransac",
    "weighted_svd",
    "weighted_svd_torch",
    "lgr",
    "fpfh_correspondences",
    "fpfh_features",
    "estimate_transform",
    "ESTIMATORS",
]

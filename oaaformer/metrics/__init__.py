"""Registration metrics of the paper (docs/guide/evaluating.md, Protocols). numpy / float64; inputs may be tensors.

* :func:`inlier_ratio`, :func:`feature_matching_recall` — IR / FMR.
* :func:`info_rmse_squared`, :func:`registration_recall_3dmatch` — 3DMatch RR (gt.info protocol);
  :func:`overlap_information_matrix` builds a gt.info-style Σ where a benchmark has none.
* :func:`transform_errors` (RRE degrees, RTE), :func:`kitti_metrics` — KITTI RR / RRE / RTE(cm).
* :func:`isotropic_errors`, :func:`modified_chamfer_distance` — ModelNet RRE / RTE / CD.
* :func:`patch_inlier_ratio`, :func:`patch_overlap_precision` — PIR / POP (ablations).
* :func:`per_scene_mean` — per-scene then mean-over-scenes reporting; :func:`recall_by_overlap` —
  RR per band of ground-truth overlap.
"""

from .aggregate import OVERLAP_BANDS, per_scene_mean, recall_by_overlap
from .correspondence import feature_match_success, feature_matching_recall, inlier_ratio
from .kitti import kitti_metrics, kitti_success
from .modelnet import modified_chamfer_distance
from .patches import overlap_labels_from_corr, overlap_precision, patch_inlier_ratio, patch_overlap_precision
from .rotation import isotropic_errors, mat2quat, relative_rotation_error, relative_translation_error, transform_errors
from .threedmatch import (
    info_registration_success,
    info_rmse_squared,
    information_matrix,
    is_evaluated_pair,
    overlap_information_matrix,
    registration_recall_3dmatch,
)

__all__ = [
    "inlier_ratio",
    "feature_match_success",
    "feature_matching_recall",
    "mat2quat",
    "relative_rotation_error",
    "relative_translation_error",
    "transform_errors",
    "isotropic_errors",
    "info_rmse_squared",
    "info_registration_success",
    "is_evaluated_pair",
    "registration_recall_3dmatch",
    "information_matrix",
    "overlap_information_matrix",
    "kitti_metrics",
    "kitti_success",
    "modified_chamfer_distance",
    "patch_inlier_ratio",
    "overlap_precision",
    "patch_overlap_precision",
    "overlap_labels_from_corr",
    "per_scene_mean",
    "recall_by_overlap",
    "OVERLAP_BANDS",
]

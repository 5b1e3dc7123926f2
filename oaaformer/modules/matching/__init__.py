"""Point matching of OAAFormer's fine level (paper Section 3.3, hard matching): optimal transport and hard matching.

* :mod:`.sinkhorn` -- ``LearnableLogOptimalTransport`` (dustbin, 100 log-domain iterations).
* :mod:`.point_matching` -- ``gather_patches``, ``scatter_region_features``, ``patch_similarity``,
  ``extract_correspondences`` (top-k / threshold / mutual), ``PatchBatch``, ``Correspondences``.
"""

from .point_matching import (
    PAD_COORDINATE,
    Correspondences,
    PatchBatch,
    extract_correspondences,
    gather_patches,
    patch_similarity,
    scatter_region_features,
)
from .sinkhorn import LearnableLogOptimalTransport

__all__ = [
    "LearnableLogOptimalTransport",
    "PatchBatch",
    "Correspondences",
    "gather_patches",
    "scatter_region_features",
    "patch_similarity",
    "extract_correspondences",
    "PAD_COORDINATE",
]

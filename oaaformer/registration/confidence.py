"""How distinct a pose's support is: the inliers of the estimated pose against those of the
best competing pose.

A wrong registration usually wins by a hair: the correspondences that are not its inliers
support some other pose about as well. A right one dominates. So after estimating ``T``, drop
every correspondence within ``exclusion x radius`` of ``T`` (the inliers and their near tail,
which would otherwise re-elect ``T`` itself), estimate a second pose from the rest and count its
inliers. The support margin ``inliers(T) / max(1, inliers(T_alt))`` is the signal the API's
success flag uses (docs/benchmarks.md, "A success signal"): the inlier ratio alone does not
separate successes from failures, because it depends on how many correspondences a cloud's
density yields.
"""

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "SupportMargin",
    "residuals",
    "support_margin",
    "success_signal",
    "MIN_INLIERS",
    "MIN_SUPPORT_MARGIN",
    "SUPPORT_EXCLUSION",
    "MIN_EST_OVERLAP",
]

MIN_CORRESPONDENCES = 3  # below this no second pose can be estimated: it has no support
# the success signal of the register API (RegisterResult.success)
MIN_INLIERS = 20
MIN_SUPPORT_MARGIN = 2.0  # inliers of the pose / of the best competing pose
SUPPORT_EXCLUSION = 2.0  # the competing pose may not use correspondences within 2x the inlier radius
MIN_EST_OVERLAP = 0.10


@dataclass(frozen=True)
class SupportMargin:
    """``num_inliers``: correspondences within ``radius`` of the pose; ``num_competing``: the
    inliers of the best pose found among those farther than ``exclusion x radius``;
    ``margin = num_inliers / max(1, num_competing)``."""

    num_inliers: int
    num_competing: int
    margin: float


def residuals(src: np.ndarray, ref: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """``(K,) float64`` distances ``|R src + t - ref|`` for ``(K, 3)`` correspondences."""
    T = np.asarray(transform, dtype=np.float64)
    return np.linalg.norm(np.asarray(src, np.float64) @ T[:3, :3].T + T[:3, 3] - np.asarray(ref, np.float64), axis=1)


def support_margin(
    src: np.ndarray,
    ref: np.ndarray,
    transform: np.ndarray,
    solve: Callable[[np.ndarray], np.ndarray | None],
    radius: float,
    exclusion: float = 2.0,
) -> SupportMargin:
    """Support of ``transform`` against the best competing pose.

    Args:
        src, ref: ``(K, 3)`` correspondences (``ref ~= R src + t`` for inliers).
        transform: ``(4, 4)`` the estimated pose.
        solve: ``keep (K,) bool -> (4, 4)`` pose estimated from the kept correspondences only,
            or None when it finds none (the API passes FSR on the correspondences' scores and
            features).
        radius: inlier radius (same units as the points), > 0.
        exclusion: correspondences with residual below ``exclusion x radius`` are left out of the
            second estimate; >= 1.
    Returns:
        :class:`SupportMargin`.
    """
    src, ref = np.asarray(src, np.float64), np.asarray(ref, np.float64)
    if src.ndim != 2 or src.shape[1:] != (3,) or ref.shape != src.shape:
        raise ValueError(f"support_margin: src and ref must both be (K, 3), got {src.shape} and {ref.shape}")
    if np.asarray(transform).shape != (4, 4):
        raise ValueError(f"support_margin: transform must be (4, 4), got {np.asarray(transform).shape}")
    if not radius > 0:
        raise ValueError(f"support_margin: radius must be > 0, got {radius}")
    if not exclusion >= 1:
        raise ValueError(f"support_margin: exclusion must be >= 1, got {exclusion}")
    resid = residuals(src, ref, transform)
    num_inliers = int((resid < radius).sum())
    keep = resid >= exclusion * radius
    num_competing = 0
    if keep.sum() >= MIN_CORRESPONDENCES:
        alt = solve(keep)
        alt = None if alt is None else np.asarray(alt, dtype=np.float64)
        if alt is not None and alt.shape == (4, 4) and np.isfinite(alt).all():
            num_competing = int((residuals(src[keep], ref[keep], alt) < radius).sum())
    return SupportMargin(num_inliers, num_competing, num_inliers / max(1, num_competing))


def success_signal(num_inliers: int, margin: float, overlap: float) -> tuple[bool, float, str]:
    """The register API's failure signal from a pose's inliers, support margin and estimated overlap.

    Success needs at least :data:`MIN_INLIERS` inliers, a support margin of at least
    :data:`MIN_SUPPORT_MARGIN` and an estimated overlap of at least :data:`MIN_EST_OVERLAP`.

    Returns:
        ``(success, confidence, status)``: ``confidence`` in [0, 1] is the geometric mean of the
        three terms, each relative to a comfortable value (50 inliers, margin 3, 30 % overlap; a
        margin of 1, a tie, gives 0); ``status`` is ``"ok"`` or says which checks failed.
    """
    checks = [
        (num_inliers >= MIN_INLIERS, f"only {num_inliers} inliers (< {MIN_INLIERS})"),
        (
            margin >= MIN_SUPPORT_MARGIN,
            f"support margin {margin:.2f} (< {MIN_SUPPORT_MARGIN:g}): another pose is almost as well supported",
        ),
        (overlap >= MIN_EST_OVERLAP, f"estimated overlap {overlap:.1%} (< {MIN_EST_OVERLAP:.0%})"),
    ]
    failed = [msg for ok, msg in checks if not ok]
    # margin 1 (a tie) gives 0, margin 3 or more gives 1
    terms = [min(1.0, num_inliers / 50.0), float(np.clip((margin - 1.0) / 2.0, 0.0, 1.0)), min(1.0, overlap / 0.3)]
    confidence = float(np.prod(terms) ** (1.0 / 3.0))
    status = "ok" if not failed else "likely failure: " + "; ".join(failed)
    return not failed, confidence, status

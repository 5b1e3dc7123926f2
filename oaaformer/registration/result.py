"""``RegistrationResult``: what every pose estimator of ``oaaformer.registration`` returns."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["RegistrationResult", "STATUS_OK", "STATUS_FALLBACK", "STATUS_FAILED"]

STATUS_OK = 0  # the estimator's own answer
STATUS_FALLBACK = 1  # FSR: every hypothesis degenerate, weighted SVD on all correspondences
STATUS_FAILED = 2  # nothing usable (too few / degenerate correspondences): identity
_STATUS_NAMES = {STATUS_OK: "ok", STATUS_FALLBACK: "fallback", STATUS_FAILED: "failed"}


def _frozen(a: Any, dtype, shape=None) -> np.ndarray:
    a = np.array(a, dtype=dtype, copy=True)
    if shape is not None and a.shape != shape:
        raise ValueError(f"RegistrationResult: expected shape {shape}, got {a.shape}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """One pose estimate, source -> reference (``ref ~= src @ R.T + t``).

    Attributes:
        transform: ``(4, 4) float64`` homogeneous transform mapping src onto ref.
        num_inliers: correspondences with ``|R src + t - ref| < radius`` under ``transform``.
        inlier_mask: ``(N,) bool`` those correspondences.
        num_hypotheses: hypotheses the estimator scored (FSR: seeds; LGR: local patches;
            RANSAC: its iteration cap, since Open3D does not report how many it ran; SVD: 1).
        num_correspondences: N, the correspondences given.
        success: False when the estimator could not produce an estimate (then ``transform`` is
            the identity and ``status == 2``); True for status 0 and 1.
        status: 0 ok, 1 fallback (FSR: weighted SVD on all correspondences), 2 failed.
        time_s: wall time of the call, seconds.
        method: ``"fsr" | "ransac" | "svd" | "lgr"``.
        message: why the status is not 0 ("" when ok).
        details: estimator-specific diagnostics (FSR: ``seed_idx``, ``hyp_inliers``, ...).
        rotation: ``(3, 3) float64``, derived from ``transform``.
        translation: ``(3,) float64``, derived from ``transform``.
        inlier_ratio: ``num_inliers / num_correspondences`` (0 when N == 0).
    Arrays are read-only copies; ``transformation`` returns a writable copy of ``transform``
    (Open3D's name).
    """

    transform: np.ndarray
    num_inliers: int
    inlier_mask: np.ndarray
    num_hypotheses: int
    num_correspondences: int
    success: bool
    status: int
    time_s: float
    method: str = ""
    message: str = ""
    details: Mapping[str, Any] = field(default_factory=dict, repr=False)
    rotation: np.ndarray = field(init=False)
    translation: np.ndarray = field(init=False)
    inlier_ratio: float = field(init=False)

    def __post_init__(self) -> None:
        T = _frozen(self.transform, np.float64, (4, 4))
        mask = _frozen(self.inlier_mask, np.bool_)
        if mask.ndim != 1:
            raise ValueError(f"RegistrationResult: inlier_mask must be (N,), got {mask.shape}")
        set_ = object.__setattr__
        set_(self, "transform", T)
        set_(self, "inlier_mask", mask)
        set_(self, "num_inliers", int(self.num_inliers))
        set_(self, "num_hypotheses", int(self.num_hypotheses))
        set_(self, "num_correspondences", int(self.num_correspondences))
        set_(self, "success", bool(self.success))
        set_(self, "status", int(self.status))
        set_(self, "time_s", float(self.time_s))
        set_(self, "rotation", _frozen(T[:3, :3], np.float64))
        set_(self, "translation", _frozen(T[:3, 3], np.float64))
        n = self.num_correspondences
        set_(self, "inlier_ratio", self.num_inliers / n if n > 0 else 0.0)

    @property
    def transformation(self) -> np.ndarray:
        """A writable copy of :attr:`transform` (the name Open3D's results use), safe to hand
        to ``torch.as_tensor``."""
        return self.transform.copy()

    @property
    def status_name(self) -> str:
        return _STATUS_NAMES.get(self.status, str(self.status))

    def __repr__(self) -> str:
        t = ", ".join(f"{x:+.4f}" for x in self.translation)
        angle = np.degrees(np.arccos(np.clip((np.trace(self.rotation) - 1.0) / 2.0, -1.0, 1.0)))
        s = (
            f"RegistrationResult(method={self.method!r}, success={self.success}, "
            f"status={self.status} ({self.status_name}), "
            f"inliers={self.num_inliers}/{self.num_correspondences} "
            f"({100.0 * self.inlier_ratio:.1f}%), hypotheses={self.num_hypotheses}, "
            f"time={1e3 * self.time_s:.2f} ms, rotation={angle:.2f} deg, translation=[{t}]"
        )
        if self.message:
            s += f", message={self.message!r}"
        return s + ")"

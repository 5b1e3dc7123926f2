"""Input preparation for the register API: reading and checking the clouds, bringing them to the
model's units and spacing, and the units checks whose warnings name the fix.

What happens to the inputs (all reported in ``RegisterResult.preprocessing`` and as warnings):

1. Both clouds are moved by one common offset (the reference centroid) and, with ``voxel_size=V``,
   scaled by ``k = v / V`` (``v``: the model's trained voxel size), so the network sees its
   trained point spacing. The transform is mapped back: ``t = t_model / k + c - R c``. A common
   offset keeps the relative placement of the clouds; float32 stays exact for large coordinates.
2. Units check: the median nearest-neighbour spacing ``s`` is compared with ``v``. Much sparser
   clouds (``s > 3 v``), or clouds that span only a few voxels, are probably in other units; the
   warning names the fix (rescale, or ``voxel_size=``) with a concrete value.
3. Clouds denser than the training data (``s < 0.35 v``) are grid-subsampled at ``v``; clouds
   still above ``max_points`` are randomly capped (seeded) with a warning.
4. Superpoint check: a cloud that would give more than ``max_superpoints`` (default 2048)
   superpoints at the coarsest level (e.g. millimetres without ``voxel_size``, or a
   ``voxel_size`` far too small) is refused at once with :class:`RegistrationInputError`: the
   coarse attention is quadratic in that count (hours and gigabytes instead of seconds).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from .errors import RegistrationInputError
from .io import check_points, read_points
from .registration.estimate import ESTIMATORS

__all__ = [
    "as_points",
    "median_spacing",
    "count_superpoints",
    "typical_extent_voxels",
    "CloudPrep",
    "PreparedPair",
    "read_pair",
    "prepare_pair",
    "check_voxel_size",
    "check_count",
    "check_estimator",
    "DEFAULT_MAX_POINTS",
    "DEFAULT_MAX_SUPERPOINTS",
]

# preprocessing thresholds, as multiples of the model voxel size v (see the module docstring)
DENSE_RATIO = 0.35  # spacing below 0.35 v: grid-subsample at v
SPARSE_RATIO = 3.0  # spacing above 3 v: units warning
MIN_EXTENT_VOXELS = 8.0  # a cloud spanning fewer voxels than this: units warning
SPACING_SAMPLE = 4000  # points used to estimate the median spacing
DEFAULT_MAX_POINTS = 30000
# superpoints per cloud at the coarsest level: training clouds have a few hundred (3DMatch
# fragments 300-450); the coarse attention and angle kNN grow with the square of the count
DEFAULT_MAX_SUPERPOINTS = 2048
MAX_MODEL_EXTENT_VOXELS = 1e12  # beyond this the scaled clouds overflow the voxel grid


def as_points(x, name: str = "points") -> np.ndarray:
    """``(N, 3) float64`` from a file path, a numpy array / tensor ``(N, 3+)`` or an Open3D cloud."""
    if isinstance(x, (str, os.PathLike)):
        return read_points(x)
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    elif type(x).__name__ == "PointCloud" and hasattr(x, "points"):  # open3d.geometry.PointCloud
        x = np.asarray(x.points)
    elif type(x).__name__ == "PointCloud" and hasattr(x, "point"):  # open3d.t.geometry.PointCloud
        x = x.point.positions.cpu().numpy()
    elif not isinstance(x, np.ndarray):
        if isinstance(x, (list, tuple)):
            x = np.asarray(x)
        else:
            raise TypeError(
                f"register: {name} must be an (N, 3) array or tensor, an Open3D point cloud or a "
                f"file path, got {type(x).__name__}"
            )
    return check_points(x, f"register: {name}")


def median_spacing(points: np.ndarray, sample: int = SPACING_SAMPLE, seed: int = 0, tree=None) -> float:
    """Median distance from (a sample of) the points to their nearest other point; ``tree``: a
    ``scipy.spatial.cKDTree`` of ``points`` already at hand (built here otherwise)."""
    from scipy.spatial import cKDTree

    from .ops import get_num_threads

    if len(points) < 2:
        return float("nan")
    rng = np.random.default_rng(seed)
    q = points if len(points) <= sample else points[rng.choice(len(points), sample, replace=False)]
    d, _ = (cKDTree(points) if tree is None else tree).query(q, k=2, workers=get_num_threads())
    nz = d[:, 1][d[:, 1] > 0]  # duplicated points say nothing about the spacing
    return float(np.median(nz)) if len(nz) else 0.0


@dataclass
class CloudPrep:
    """What preprocessing did to one cloud (spacings in input units)."""

    num_input: int
    num_used: int
    spacing: float
    extent: float
    downsampled: bool = False
    capped: bool = False
    superpoints: int = 0  # at the coarsest level of the backbone


def _prepare_cloud(
    pts_m: np.ndarray, name: str, v: float, scale: float, max_points: int, rng: np.random.Generator, notes: list[str]
) -> tuple[np.ndarray, CloudPrep]:
    """One cloud already centred and scaled to model units -> ``(n, 3) float32`` network input."""
    from .ops import grid_subsample

    spacing_m = median_spacing(pts_m)
    extent_m = float(np.ptp(pts_m, axis=0).max())
    prep = CloudPrep(len(pts_m), len(pts_m), spacing_m / scale, extent_m / scale)
    out = pts_m
    if spacing_m < DENSE_RATIO * v or len(out) > max_points:
        sub = grid_subsample(np.ascontiguousarray(out, dtype=np.float64), np.array([len(out)], np.int64), v)
        out = np.asarray(sub.points, dtype=np.float64)
        prep.downsampled = True
    if len(out) > max_points:
        out = out[np.sort(rng.choice(len(out), max_points, replace=False))]
        prep.capped = True
    prep.num_used = len(out)
    if prep.capped or (prep.downsampled and prep.num_input > max_points):
        notes.append(
            f"{name}: {prep.num_input} points is more than max_points={max_points}; downsampled to "
            f"{prep.num_used} (grid at the model voxel, {v / scale:.4g} input units"
            + (f", then a random subset of {max_points}" if prep.capped else "")
            + ")"
        )
    return out.astype(np.float32), prep


def count_superpoints(points_m: np.ndarray, cfg) -> int:
    """Superpoints of one cloud (model units, as the network gets it) at the coarsest backbone
    level: the grid subsampling of :func:`oaaformer.data.pyramid.build_pyramid`, level by level."""
    from .ops import grid_subsample

    bb = cfg.backbone
    pts = np.ascontiguousarray(points_m, dtype=np.float32)
    first = 0 if bb.subsample_first_level else 1
    for level in range(first, int(bb.num_stages)):
        if len(pts) <= 1:
            break
        pts = np.asarray(
            grid_subsample(pts, np.array([len(pts)], np.int64), float(bb.init_voxel_size) * 2**level).points
        )
    return int(len(pts))


def _check_superpoints(name: str, prep: CloudPrep, cfg, voxel_size, limit: int) -> None:
    """Refuse a cloud the coarse stage cannot handle, before any network work."""
    if prep.superpoints <= limit:
        return
    v, units = float(cfg.backbone.init_voxel_size), cfg.data.units
    suggest = f"{prep.extent / typical_extent_voxels(cfg):.3g}"
    given = f"with voxel_size={voxel_size:g}" if voxel_size is not None else "without voxel_size"
    raise RegistrationInputError(
        f"register: {name} would give {prep.superpoints} superpoints {given} (the model handles up to "
        f"max_superpoints={limit}; its training clouds have a few hundred): the cloud is far sparser or "
        f"larger than the training data at the model voxel {v:g} {units} (median spacing {prep.spacing:.4g}, "
        f"extent {prep.extent:.4g} input units), e.g. millimetres instead of metres. Pass voxel_size={suggest} "
        f"(CLI: --voxel-size {suggest}), rescale or crop the clouds, or raise max_superpoints"
    )


def typical_extent_voxels(cfg) -> float:
    """Typical cloud size of the training data in model voxels (unit-sphere objects at 0.05:
    40; 3 m indoor fragments at 2.5 cm: 120; KITTI scans of about +-50 m at 0.3 m: 330)."""
    if cfg.data.units == "object":
        return 40.0
    return 330.0 if "kitti" in cfg.data.dataset else 120.0


def _units_warnings(name: str, prep: CloudPrep, cfg, scale: float, voxel_size) -> list[str]:
    """The units/scale check of one cloud: messages naming a concrete fix.

    The suggested ``voxel_size`` makes the cloud span as many model voxels as typical training
    clouds do (the spacing alone cannot tell a dense scan from a small one)."""
    v, units = float(cfg.backbone.init_voxel_size), cfg.data.units
    v_user = v / scale  # the model voxel expressed in the input's units
    given = (
        f"voxel_size={voxel_size:g} maps the model voxel {v:g} {units} to"
        if voxel_size
        else f"the model voxel is {v:g} {units} ="
    )
    suggest = f"{prep.extent / typical_extent_voxels(cfg):.3g}"
    fix = (
        f"Fix: pass voxel_size={suggest} (CLI: --voxel-size {suggest}; the size in your units that "
        f"matches the model's {v:g} {units}), rescale the clouds, or use weights trained at this scale"
    )
    if prep.spacing > SPARSE_RATIO * v_user:
        return [
            f"{name}: median point spacing {prep.spacing:.4g} is {prep.spacing / v_user:.1f}x the model "
            f"voxel ({given} {v_user:.4g} input units): the cloud is much sparser than the training data, "
            f"probably in other units (e.g. millimetres instead of metres: multiply by 0.001). {fix}"
        ]
    if prep.extent < MIN_EXTENT_VOXELS * v_user:
        return [
            f"{name}: the cloud spans {prep.extent:.4g} input units, only {prep.extent / v_user:.1f} model "
            f"voxels ({given} {v_user:.4g} input units): it is much smaller than the training data "
            f"(about {typical_extent_voxels(cfg):.0f} voxels), e.g. an object given to a scene model or "
            f"metres given to a model trained in smaller units. {fix}"
        ]
    return []


@dataclass
class PreparedPair:
    """One pair ready for the network: the inputs, the clouds in model units and how to map back."""

    src_in: np.ndarray  # (N, 3) float64, input units
    ref_in: np.ndarray
    src_m: np.ndarray  # (n, 3) float32 network input (model units)
    ref_m: np.ndarray
    centre: np.ndarray  # (3,) float64, input units
    scale: float
    prep: dict[str, Any]
    notes: list[str]
    units_notes: list[str] = field(default_factory=list)  # failed units checks (success False)


def check_estimator(estimator: str) -> str:
    """The estimator name in lower case; RegistrationInputError unless it is one of ``ESTIMATORS``."""
    if not isinstance(estimator, str) or estimator.lower() not in ESTIMATORS:
        raise RegistrationInputError(f"register: estimator must be one of {', '.join(ESTIMATORS)}, got {estimator!r}")
    return estimator.lower()


def read_pair(src, ref, index: str = "") -> tuple[np.ndarray, np.ndarray]:
    """Both clouds as ``(N, 3) float64``, checked before any model is loaded."""
    src_in = as_points(src, f"src{index}")
    ref_in = as_points(ref, f"ref{index}")
    if src_in.shape == ref_in.shape and np.array_equal(src_in, ref_in):
        raise RegistrationInputError(
            f"register: src{index} and ref{index} are identical ({len(src_in)} points); nothing to "
            f"register (the same file or array given twice?)"
        )
    for name, pts in (("src", src_in), ("ref", ref_in)):
        if len(pts) < 3:
            raise RegistrationInputError(f"register: {name}{index} has {len(pts)} point(s), need at least 3")
    return src_in, ref_in


def check_voxel_size(voxel_size) -> None:
    if voxel_size is not None:
        if (
            isinstance(voxel_size, bool)
            or not isinstance(voxel_size, (int, float, np.floating, np.integer))
            or not np.isfinite(voxel_size)
            or voxel_size <= 0
        ):
            raise RegistrationInputError(f"register: voxel_size must be a positive number, got {voxel_size!r}")


def check_count(value, name: str, minimum: int, default=None) -> int | None:
    """An int argument >= ``minimum`` (None gives ``default``); RegistrationInputError otherwise."""
    if value is None:
        return default
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise RegistrationInputError(f"register: {name} must be an int >= {minimum}, got {value!r}")
    return int(value)


def prepare_pair(
    src_in: np.ndarray,
    ref_in: np.ndarray,
    cfg,
    voxel_size,
    max_points,
    seed,
    index: str = "",
    max_superpoints: int = DEFAULT_MAX_SUPERPOINTS,
) -> PreparedPair:
    v = float(cfg.backbone.init_voxel_size)
    scale = v / float(voxel_size) if voxel_size is not None else 1.0
    centre = ref_in.mean(axis=0)
    for name, pts in (("src", src_in), ("ref", ref_in)):
        span = float(np.ptp(pts, axis=0).max()) * scale / v
        if not span < MAX_MODEL_EXTENT_VOXELS:  # the voxel grid would overflow (also catches inf)
            given = f"voxel_size={voxel_size:g}" if voxel_size is not None else "the model voxel"
            raise RegistrationInputError(
                f"register: {name}{index} spans {span:.3g} voxels at {given}; far too many for any model "
                f"(the training clouds span about {typical_extent_voxels(cfg):.0f}): pass a voxel_size "
                f"near {float(np.ptp(pts, axis=0).max()) / typical_extent_voxels(cfg):.3g} (the size in your "
                f"units that matches the model's {v:g} {cfg.data.units})"
            )
    rng = np.random.default_rng(seed)
    notes: list[str] = []
    src_m, src_prep = _prepare_cloud((src_in - centre) * scale, f"src{index}", v, scale, max_points, rng, notes)
    ref_m, ref_prep = _prepare_cloud((ref_in - centre) * scale, f"ref{index}", v, scale, max_points, rng, notes)
    units_notes: list[str] = []
    for name, p in (("src", src_prep), ("ref", ref_prep)):
        units_notes.extend(_units_warnings(f"{name}{index}", p, cfg, scale, voxel_size))
    notes.extend(units_notes)
    for name, p, pts in (("src", src_prep, src_m), ("ref", ref_prep, ref_m)):
        p.superpoints = count_superpoints(pts, cfg)
        _check_superpoints(f"{name}{index}", p, cfg, voxel_size, max_superpoints)
    for name, pts in (("src", src_m), ("ref", ref_m)):
        if len(pts) < 3:
            raise RegistrationInputError(
                f"register: {name}{index} keeps {len(pts)} point(s) at the model voxel size; the cloud "
                f"is too small for this model (pass voxel_size= smaller, see the warning above)"
            )
    prep = {
        "src": dataclasses.asdict(src_prep),
        "ref": dataclasses.asdict(ref_prep),
        "centre": centre.tolist(),
        "scale": scale,
    }
    return PreparedPair(src_in, ref_in, src_m, ref_m, centre, scale, prep, notes, units_notes)


def to_user(pts_m, p: PreparedPair) -> np.ndarray:
    """Model-unit points of pair ``p`` back in the input's units and frame, ``(N, 3) float64``."""
    return np.asarray(pts_m, dtype=np.float64) / p.scale + p.centre

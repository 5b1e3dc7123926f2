"""User-facing registration: ``register(src, ref)``, ``register_many(pairs)``, ``load_model()``.

Two scans in, a pose out, with no dataset and no ground truth::

    import oaaformer
    res = oaaformer.register("scan_a.ply", "scan_b.ply")      # bundled 'scenes' weights
    res.transform       # (4, 4) float64: ref ~= src @ R.T + t
    print(res.summary())

What happens to the inputs (all reported in ``res.preprocessing`` and as warnings):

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

Warnings are issued as each pair is prepared, before the network runs. A pair that fails the
units check, or whose clouds are smaller than the inlier radius (every pose would then look
consistent), always gets ``success=False``.

The network always runs in eval mode under ``torch.inference_mode``; the estimate depends only on
the inputs (no ground truth is read).
"""
from __future__ import annotations

import dataclasses
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from .io import check_points, load_checkpoint, load_state_checked, read_points

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
# bundled weights name -> the preset it was trained with; see docs/model_card.md
BUNDLED = {"scenes": "synthetic-scenes", "objects": "synthetic", "objects-tiny": "tiny"}
DEFAULT_WEIGHTS = "scenes"   # indoor scans, 2.5 cm voxels
DEMO_WEIGHTS = "objects"     # the demo's object-scale model
# interim: a small model trained on the CPU, used by the demo until the GPU 'objects' weights ship
DEMO_FALLBACK_WEIGHTS = "objects-tiny"
UNTRAINED = "untrained"
ESTIMATORS = ("fsr", "lgr", "svd", "ransac")

# preprocessing thresholds, as multiples of the model voxel size v (see module docstring)
DENSE_RATIO = 0.35      # spacing below 0.35 v: grid-subsample at v
SPARSE_RATIO = 3.0      # spacing above 3 v: units warning
MIN_EXTENT_VOXELS = 8.0  # a cloud spanning fewer voxels than this: units warning
SPACING_SAMPLE = 4000   # points used to estimate the median spacing
DEFAULT_MAX_POINTS = 30000
# superpoints per cloud at the coarsest level: training clouds have a few hundred (3DMatch
# fragments 300-450); the coarse attention and angle kNN grow with the square of the count
DEFAULT_MAX_SUPERPOINTS = 2048
MAX_MODEL_EXTENT_VOXELS = 1e12  # beyond this the scaled clouds overflow the voxel grid
# success heuristic (see RegisterResult.success)
MIN_INLIERS = 20
MIN_SUPPORT_MARGIN = 2.0   # inliers of the pose / of the best competing pose (registration.confidence)
SUPPORT_EXCLUSION = 2.0    # the competing pose may not use correspondences within 2x the inlier radius
MIN_EST_OVERLAP = 0.10


class OAAFormerWarning(UserWarning):
    """Input problems the API fixed or suspects (units, downsampling, untrained weights)."""


class RegistrationInputError(ValueError):
    """Inputs that cannot be registered (identical clouds, too few points, bad arguments)."""


class WeightsNotAvailableError(FileNotFoundError):
    """The requested bundled weights are not shipped with this installation."""


# ------------------------------------------------------------------------------------ weights

def bundled_weights() -> Dict[str, Path]:
    """Bundled checkpoints present in this installation: ``{name: path}``."""
    if not WEIGHTS_DIR.is_dir():
        return {}
    return {p.stem: p for p in sorted(WEIGHTS_DIR.glob("*.pth"))}


@dataclass
class ModelInfo:
    """Where a loaded model came from (``model.oaaformer_info``)."""
    weights: str              # checkpoint path, bundled name, or "UNTRAINED"
    trained: bool
    config_name: str
    voxel_size: float
    units: str
    step: Optional[int] = None
    package_version: Optional[str] = None


_MODEL_CACHE: Dict[tuple, torch.nn.Module] = {}
_MODEL_CACHE_SIZE = 3


def _resolve_device(device) -> torch.device:
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise RegistrationInputError(f"register: device must be 'cpu' or 'cuda', got {device!r}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RegistrationInputError(
            f"register: device {str(dev)!r} requested but CUDA is not available (torch "
            f"{torch.__version__}, CUDA build {torch.version.cuda or 'none'}); use device='cpu'")
    if dev.type not in ("cpu", "cuda"):
        raise RegistrationInputError(f"register: device must be 'cpu' or 'cuda', got {device!r}")
    return dev


def _resolve_config(config):
    from .config import Config, load_config
    if config is None or isinstance(config, Config):
        return config
    if isinstance(config, (str, os.PathLike)):
        return load_config(config)
    raise TypeError(f"load_model: config must be a preset name, a .yaml path or a Config, got {type(config).__name__}")


def _is_bundled_name(weights: str) -> bool:
    return os.sep not in weights and "/" not in weights and not Path(weights).suffix


def weights_path(weights: str, caller: str = "load_model") -> Path:
    """The file behind a bundled weights name (``'scenes'``, ``'objects'``, ...) or a checkpoint path.

    Raises:
        WeightsNotAvailableError: a bundled name whose file is not shipped in this installation.
        FileNotFoundError: a path that does not exist.
    """
    if _is_bundled_name(weights):
        path = WEIGHTS_DIR / f"{weights}.pth"
        if not path.is_file():
            have = sorted(bundled_weights())
            known = ", ".join(repr(n) for n in BUNDLED)
            raise WeightsNotAvailableError(
                f"{caller}: bundled weights {weights!r} are not available in this installation "
                f"({path} is missing; bundled now: {', '.join(have) if have else 'none yet'}; "
                f"planned: {known}); pass weights=<checkpoint.pth> (CLI: --weights), e.g. one "
                f"trained with `python -m oaaformer.train`")
        return path
    path = Path(weights)
    if not path.exists():
        raise FileNotFoundError(f"{caller}: weights file {str(path)!r} does not exist")
    return path


def load_model(weights: Union[str, os.PathLike, None] = None, config=None, device=None) -> torch.nn.Module:
    """Build the network and load its weights, in eval mode on ``device``.

    Args:
        weights: ``None`` (the bundled ``'scenes'`` weights), a bundled name (``'scenes'``,
            ``'objects'``), a checkpoint path (any config: its stored config, voxel size and
            neighbour limits are used), or ``'untrained'`` (random weights, seeded; for smoke
            tests and the demo before weights exist - results are meaningless).
        config: preset name, ``.yaml`` path or Config. Used for ``'untrained'`` (default the
            ``'synthetic'`` preset) and for checkpoints that store no config; with a
            self-describing checkpoint it replaces the stored config (its weights must fit).
        device: ``'cpu'``, ``'cuda'`` or None (CUDA if available).

    Returns:
        The model (``model.cfg`` its Config, ``model.oaaformer_info`` a :class:`ModelInfo`).
        Models are cached per (weights file, config, device).

    Raises:
        WeightsNotAvailableError: bundled weights not shipped in this installation.
        FileNotFoundError / CheckpointError: missing or corrupt checkpoint.
        CheckpointMismatchError: the weights do not fit the config (lists the keys).
    """
    from . import __version__
    from .config import config_from_dict, config_to_dict
    from .models import build_model

    dev = _resolve_device(device)
    cfg = _resolve_config(config)
    if weights is None:
        weights = DEFAULT_WEIGHTS
    weights = str(weights) if isinstance(weights, os.PathLike) else weights
    if not isinstance(weights, str):
        raise TypeError(f"load_model: weights must be a path or a bundled name, got {type(weights).__name__}")
    cfg_key = None if cfg is None else repr(config_to_dict(cfg))

    if weights.lower() == UNTRAINED:
        cfg = cfg if cfg is not None else _resolve_config(BUNDLED[DEMO_WEIGHTS])
        key = (UNTRAINED, repr(config_to_dict(cfg)), str(dev))
        if key in _MODEL_CACHE:
            return _MODEL_CACHE[key]
        with torch.random.fork_rng(devices=[]):  # seeded, without touching the caller's RNG
            torch.manual_seed(0)
            model = build_model(cfg)
        info = ModelInfo("UNTRAINED", False, cfg.name, float(cfg.backbone.init_voxel_size), cfg.data.units,
                         None, __version__)
        return _cache(key, _finish_model(model, info, dev))

    path = weights_path(weights, caller="load_model")
    label = weights if _is_bundled_name(weights) else str(path)
    stat = path.stat()
    key = (str(path.resolve()), stat.st_mtime_ns, stat.st_size, cfg_key, str(dev))
    if key in _MODEL_CACHE:
        return _MODEL_CACHE[key]
    ckpt = load_checkpoint(path, map_location="cpu")
    if cfg is None:
        if ckpt.get("config") is None:
            raise RegistrationInputError(
                f"load_model: {str(path)!r} stores no config (a bare state dict); pass config=<preset> "
                f"naming the config it was trained with")
        try:
            cfg = config_from_dict(ckpt["config"])
        except (ValueError, TypeError) as exc:
            raise RegistrationInputError(f"load_model: {str(path)!r} stores an invalid config: "
                                         f"{' '.join(str(exc).split())}") from None
    if cfg.backbone.neighbor_limits is None and ckpt.get("neighbor_limits"):
        cfg = dataclasses.replace(cfg, backbone=dataclasses.replace(
            cfg.backbone, neighbor_limits=list(ckpt["neighbor_limits"])))
    model = build_model(cfg)
    load_state_checked(model, ckpt, model_config=cfg)
    # a checkpoint saved before the first optimiser step holds initial weights
    info = ModelInfo(label, ckpt.get("step") != 0, cfg.name, float(cfg.backbone.init_voxel_size), cfg.data.units,
                     ckpt.get("step"), ckpt.get("package_version"))
    return _cache(key, _finish_model(model, info, dev))


def _finish_model(model, info: ModelInfo, dev: torch.device):
    model.eval()
    model.to(dev)
    model.oaaformer_info = info
    return model


def _cache(key, model):
    while len(_MODEL_CACHE) >= _MODEL_CACHE_SIZE:
        _MODEL_CACHE.pop(next(iter(_MODEL_CACHE)))
    _MODEL_CACHE[key] = model
    return model


# ------------------------------------------------------------------------------------- inputs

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
            raise TypeError(f"register: {name} must be an (N, 3) array or tensor, an Open3D point cloud or a "
                            f"file path, got {type(x).__name__}")
    return check_points(x, f"register: {name}")


def median_spacing(points: np.ndarray, sample: int = SPACING_SAMPLE, seed: int = 0) -> float:
    """Median distance from (a sample of) the points to their nearest other point."""
    from scipy.spatial import cKDTree
    if len(points) < 2:
        return float("nan")
    rng = np.random.default_rng(seed)
    q = points if len(points) <= sample else points[rng.choice(len(points), sample, replace=False)]
    d, _ = cKDTree(points).query(q, k=2)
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
    superpoints: int = 0        # at the coarsest level of the backbone


def _prepare_cloud(pts_m: np.ndarray, name: str, v: float, scale: float, max_points: int,
                   rng: np.random.Generator, notes: List[str]) -> Tuple[np.ndarray, CloudPrep]:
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
        notes.append(f"{name}: {prep.num_input} points is more than max_points={max_points}; downsampled to "
                     f"{prep.num_used} (grid at the model voxel, {v / scale:.4g} input units"
                     + (f", then a random subset of {max_points}" if prep.capped else "") + ")")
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
        pts = np.asarray(grid_subsample(pts, np.array([len(pts)], np.int64),
                                        float(bb.init_voxel_size) * 2 ** level).points)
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
        f"(CLI: --voxel-size {suggest}), rescale or crop the clouds, or raise max_superpoints")


def typical_extent_voxels(cfg) -> float:
    """Typical cloud size of the training data in model voxels (unit-sphere objects at 0.05:
    40; 3 m indoor fragments at 2.5 cm: 120; KITTI scans of about +-50 m at 0.3 m: 330)."""
    if cfg.data.units == "object":
        return 40.0
    return 330.0 if "kitti" in cfg.data.dataset else 120.0


def _units_warnings(name: str, prep: CloudPrep, cfg, scale: float, voxel_size) -> List[str]:
    """The units/scale check of one cloud: messages naming a concrete fix.

    The suggested ``voxel_size`` makes the cloud span as many model voxels as typical training
    clouds do (the spacing alone cannot tell a dense scan from a small one)."""
    v, units = float(cfg.backbone.init_voxel_size), cfg.data.units
    v_user = v / scale  # the model voxel expressed in the input's units
    given = f"voxel_size={voxel_size:g} maps the model voxel {v:g} {units} to" if voxel_size else \
        f"the model voxel is {v:g} {units} ="
    suggest = f"{prep.extent / typical_extent_voxels(cfg):.3g}"
    fix = (f"Fix: pass voxel_size={suggest} (CLI: --voxel-size {suggest}; the size in your units that "
           f"matches the model's {v:g} {units}), rescale the clouds, or use weights trained at this scale")
    if prep.spacing > SPARSE_RATIO * v_user:
        return [f"{name}: median point spacing {prep.spacing:.4g} is {prep.spacing / v_user:.1f}x the model "
                f"voxel ({given} {v_user:.4g} input units): the cloud is much sparser than the training data, "
                f"probably in other units (e.g. millimetres instead of metres: multiply by 0.001). {fix}"]
    if prep.extent < MIN_EXTENT_VOXELS * v_user:
        return [f"{name}: the cloud spans {prep.extent:.4g} input units, only {prep.extent / v_user:.1f} model "
                f"voxels ({given} {v_user:.4g} input units): it is much smaller than the training data "
                f"(about {typical_extent_voxels(cfg):.0f} voxels), e.g. an object given to a scene model or "
                f"metres given to a model trained in smaller units. {fix}"]
    return []


# ------------------------------------------------------------------------------------- result

@dataclass
class RegisterResult:
    """The outcome of :func:`register` (all coordinates in the input's units and frames).

    Attributes:
        transform: ``(4, 4) float64``, source -> reference (``ref ~= src @ R.T + t``).
        src_corr_points, ref_corr_points: ``(K, 3) float64`` correspondences; ``corr_scores (K,)``.
        corr_inliers: ``(K,) bool``, correspondences consistent with ``transform`` (residual
            below the model's acceptance radius).
        src_overlap_points, ref_overlap_points: ``(b, 3)`` / ``(a, 3)`` superpoints and
            ``src_overlap (b,)``, ``ref_overlap (a,)``: the network's predicted overlap in [0, 1].
        num_inliers, inlier_ratio: inlier count and fraction of the K correspondences.
        estimated_overlap: fraction of the source points that land within ``overlap_radius`` of the
            reference after ``transform``; ``estimated_overlap_ref`` the other way round.
        predicted_overlap_src / _ref: fraction of superpoints predicted overlapping (> theta_o).
        num_competing_inliers, support_margin: the inliers of the best competing pose, estimated
            by FSR from the correspondences farther than 2x the inlier radius from ``transform``,
            and ``num_inliers / max(1, num_competing_inliers)``
            (:func:`oaaformer.registration.confidence.support_margin`).
        success, confidence, status: the failure signal: success needs >= 20 inliers, a support
            margin >= 2 and an estimated overlap >= 10 %; confidence in [0, 1] is the geometric
            mean of the three, each relative to a comfortable value (50 inliers, margin 3, 30 %);
            status says which check failed. A heuristic, calibrated on synthetic validation pairs
            and the real 3DMatch samples (docs/benchmarks.md, "A success signal"): it flags most
            failures, not all. An estimator that finds no pose (identity), or an untrained model,
            always gives success False.
        estimator_status: the estimator's own status (``ok``, ``fallback``, ``failed``).
        timings: seconds per stage (``model``, ``preprocess``, ``collate``, ``network``, ``pose``,
            ``diagnostics``, ``total``).
        src_points, ref_points: the clouds as the network saw them (after downsampling).
    """
    transform: np.ndarray
    src_corr_points: np.ndarray
    ref_corr_points: np.ndarray
    corr_scores: np.ndarray
    corr_inliers: np.ndarray
    src_overlap_points: np.ndarray
    src_overlap: np.ndarray
    ref_overlap_points: np.ndarray
    ref_overlap: np.ndarray
    num_inliers: int
    inlier_ratio: float
    num_competing_inliers: int
    support_margin: float
    estimated_overlap: float
    estimated_overlap_ref: float
    predicted_overlap_src: float
    predicted_overlap_ref: float
    success: bool
    confidence: float
    status: str
    estimator: str
    estimator_status: str
    weights: str
    trained: bool
    config_name: str
    model_voxel_size: float
    scale: float
    inlier_radius: float
    overlap_radius: float
    device: str
    src_points: np.ndarray
    ref_points: np.ndarray
    preprocessing: Dict[str, Any] = field(default_factory=dict)
    timings: Dict[str, float] = field(default_factory=dict)
    warnings: List[str] = field(default_factory=list)

    @property
    def rotation(self) -> np.ndarray:
        return self.transform[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        return self.transform[:3, 3]

    @property
    def num_correspondences(self) -> int:
        return int(len(self.corr_scores))

    def apply(self, points) -> np.ndarray:
        """Move source points onto the reference: ``(N, 3) float64``."""
        pts = as_points(points, "points")
        return pts @ self.rotation.T + self.translation

    def summary(self) -> str:
        """A few human-readable lines (the CLI prints them)."""
        t = self.timings
        stages = ", ".join(f"{k} {v:.2f}s" for k, v in t.items() if k != "total")
        pre = self.preprocessing
        lines = [
            f"status: {self.status} (confidence {self.confidence:.2f})"
            + ("" if self.trained else "  [UNTRAINED MODEL: random weights, the estimate is meaningless]"),
            f"correspondences: {self.num_correspondences}, inliers {self.num_inliers} "
            f"({self.inlier_ratio:.1%}) within {self.inlier_radius:.4g}; best competing pose "
            f"{self.num_competing_inliers} (support margin {self.support_margin:.2f})",
            f"estimated overlap: {self.estimated_overlap:.1%} of source, {self.estimated_overlap_ref:.1%} "
            f"of reference within {self.overlap_radius:.4g}; predicted overlap (superpoints): "
            f"{self.predicted_overlap_src:.1%} source, {self.predicted_overlap_ref:.1%} reference",
            f"points used: source {pre['src']['num_used']}/{pre['src']['num_input']}, reference "
            f"{pre['ref']['num_used']}/{pre['ref']['num_input']}; model {self.config_name} "
            f"(voxel {self.model_voxel_size:g}), weights {self.weights}, estimator {self.estimator}, "
            f"scale {self.scale:g}, device {self.device}",
            f"time: {t.get('total', float('nan')):.2f}s ({stages})",
        ]
        return "\n".join(lines)

    def to_dict(self, arrays: bool = False) -> Dict[str, Any]:
        """JSON-ready dict: the transform and every diagnostic; with ``arrays`` also the
        correspondences and overlap scores."""
        out = {
            "transform": self.transform.tolist(), "success": bool(self.success),
            "confidence": float(self.confidence), "status": self.status,
            "num_correspondences": self.num_correspondences, "num_inliers": int(self.num_inliers),
            "inlier_ratio": float(self.inlier_ratio), "num_competing_inliers": int(self.num_competing_inliers),
            "support_margin": float(self.support_margin), "estimated_overlap": float(self.estimated_overlap),
            "estimated_overlap_ref": float(self.estimated_overlap_ref),
            "predicted_overlap_src": float(self.predicted_overlap_src),
            "predicted_overlap_ref": float(self.predicted_overlap_ref),
            "inlier_radius": float(self.inlier_radius), "overlap_radius": float(self.overlap_radius),
            "estimator": self.estimator, "estimator_status": self.estimator_status,
            "weights": self.weights, "trained": bool(self.trained),
            "config": self.config_name, "model_voxel_size": self.model_voxel_size, "scale": self.scale,
            "device": self.device, "preprocessing": self.preprocessing,
            "timings": {k: float(v) for k, v in self.timings.items()}, "warnings": list(self.warnings),
        }
        if arrays:
            for k in ("src_corr_points", "ref_corr_points", "corr_scores", "corr_inliers", "src_overlap_points",
                      "src_overlap", "ref_overlap_points", "ref_overlap"):
                out[k] = np.asarray(getattr(self, k)).tolist()
        return out

    def __repr__(self) -> str:
        rows = np.array2string(self.transform, precision=4, suppress_small=True, separator=", ")
        return (f"RegisterResult(status={self.status!r}, confidence={self.confidence:.2f}, "
                f"inliers={self.num_inliers}/{self.num_correspondences}, "
                f"estimated_overlap={self.estimated_overlap:.2f}, trained={self.trained},\n"
                f"  transform={rows})")


def _success(num_inliers: int, margin: float, overlap: float) -> Tuple[bool, float, str]:
    checks = [(num_inliers >= MIN_INLIERS, f"only {num_inliers} inliers (< {MIN_INLIERS})"),
              (margin >= MIN_SUPPORT_MARGIN, f"support margin {margin:.2f} (< {MIN_SUPPORT_MARGIN:g}): another "
                                             f"pose is almost as well supported"),
              (overlap >= MIN_EST_OVERLAP, f"estimated overlap {overlap:.1%} (< {MIN_EST_OVERLAP:.0%})")]
    failed = [msg for ok, msg in checks if not ok]
    # margin 1 (a tie) gives 0, margin 3 or more gives 1
    terms = [min(1.0, num_inliers / 50.0), float(np.clip((margin - 1.0) / 2.0, 0.0, 1.0)), min(1.0, overlap / 0.3)]
    confidence = float(np.prod(terms) ** (1.0 / 3.0))
    status = "ok" if not failed else "likely failure: " + "; ".join(failed)
    return not failed, confidence, status


# ------------------------------------------------------------------------------------ register

@dataclass
class _Prepared:
    src_in: np.ndarray          # (N, 3) float64, input units
    ref_in: np.ndarray
    src_m: np.ndarray           # (n, 3) float32 network input (model units)
    ref_m: np.ndarray
    centre: np.ndarray          # (3,) float64, input units
    scale: float
    prep: Dict[str, Any]
    notes: List[str]
    units_notes: List[str] = field(default_factory=list)  # failed units checks (success False)


def _check_estimator(estimator: str) -> str:
    if not isinstance(estimator, str) or estimator.lower() not in ESTIMATORS:
        raise RegistrationInputError(f"register: estimator must be one of {', '.join(ESTIMATORS)}, got {estimator!r}")
    return estimator.lower()


def _read_pair(src, ref, index: str = "") -> Tuple[np.ndarray, np.ndarray]:
    """Both clouds as ``(N, 3) float64``, checked before any model is loaded."""
    src_in = as_points(src, f"src{index}")
    ref_in = as_points(ref, f"ref{index}")
    if src_in.shape == ref_in.shape and np.array_equal(src_in, ref_in):
        raise RegistrationInputError(
            f"register: src{index} and ref{index} are identical ({len(src_in)} points); nothing to "
            f"register (the same file or array given twice?)")
    for name, pts in (("src", src_in), ("ref", ref_in)):
        if len(pts) < 3:
            raise RegistrationInputError(f"register: {name}{index} has {len(pts)} point(s), need at least 3")
    return src_in, ref_in


def _check_voxel_size(voxel_size) -> None:
    if voxel_size is not None:
        if isinstance(voxel_size, bool) or not isinstance(voxel_size, (int, float, np.floating, np.integer)) \
                or not np.isfinite(voxel_size) or voxel_size <= 0:
            raise RegistrationInputError(f"register: voxel_size must be a positive number, got {voxel_size!r}")


def _check_count(value, name: str, minimum: int, default=None) -> Optional[int]:
    """An int argument >= ``minimum`` (None gives ``default``); RegistrationInputError otherwise."""
    if value is None:
        return default
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise RegistrationInputError(f"register: {name} must be an int >= {minimum}, got {value!r}")
    return int(value)


def _prepare_pair(src_in: np.ndarray, ref_in: np.ndarray, cfg, voxel_size, max_points, seed,
                  index: str = "", max_superpoints: int = DEFAULT_MAX_SUPERPOINTS) -> _Prepared:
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
                f"units that matches the model's {v:g} {cfg.data.units})")
    rng = np.random.default_rng(seed)
    notes: List[str] = []
    src_m, src_prep = _prepare_cloud((src_in - centre) * scale, f"src{index}", v, scale, max_points, rng, notes)
    ref_m, ref_prep = _prepare_cloud((ref_in - centre) * scale, f"ref{index}", v, scale, max_points, rng, notes)
    units_notes: List[str] = []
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
                f"is too small for this model (pass voxel_size= smaller, see the warning above)")
    prep = {"src": dataclasses.asdict(src_prep), "ref": dataclasses.asdict(ref_prep),
            "centre": centre.tolist(), "scale": scale}
    return _Prepared(src_in, ref_in, src_m, ref_m, centre, scale, prep, notes, units_notes)


def _to_user(pts_m, p: _Prepared) -> np.ndarray:
    return np.asarray(pts_m, dtype=np.float64) / p.scale + p.centre


def _np(t) -> np.ndarray:
    return t.detach().cpu().numpy() if isinstance(t, torch.Tensor) else np.asarray(t)


_PER_CORRESPONDENCE = ("src_corr_points", "ref_corr_points", "corr_scores", "src_corr_feats", "ref_corr_feats",
                       "corr_patch")


def _support_margin(model, pair: Dict[str, Any], src_c: np.ndarray, ref_c: np.ndarray, T_m: np.ndarray,
                    tau: float):
    """The pose's support against the best competing FSR pose (model units)."""
    from .registration.confidence import support_margin

    def solve(keep: np.ndarray):
        idx = torch.as_tensor(np.flatnonzero(keep), device=pair["src_corr_points"].device)
        rest = {k: pair[k][idx] for k in _PER_CORRESPONDENCE if pair.get(k) is not None}
        alt = model.estimate(rest, method="fsr")
        return np.asarray(alt.transform) if alt.success else None

    return support_margin(src_c, ref_c, T_m, solve, tau, SUPPORT_EXCLUSION)


def _finish_pair(model, pair: Dict[str, Any], p: _Prepared, estimator: str, timings: Dict[str, float]) -> RegisterResult:
    from scipy.spatial import cKDTree
    cfg, info = model.cfg, model.oaaformer_info
    t0 = time.perf_counter()
    est = model.estimate(pair, method=estimator)  # a registration.RegistrationResult
    T_m = np.asarray(est.transform, dtype=np.float64)
    timings["pose"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if T_m.shape != (4, 4) or not np.isfinite(T_m).all():
        raise RuntimeError(f"register: the {estimator} estimator returned a non-finite or mis-shaped "
                           f"transform {T_m.shape}")
    R, t_m = T_m[:3, :3], T_m[:3, 3]
    # back to input units/frames: ref = R src + (t_m / k + c - R c)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t_m / p.scale + p.centre - R @ p.centre
    src_c, ref_c = _np(pair["src_corr_points"]).astype(np.float64), _np(pair["ref_corr_points"]).astype(np.float64)
    scores = _np(pair["corr_scores"]).astype(np.float64)
    tau = float(cfg.pose.acceptance_radius)
    resid = np.linalg.norm(src_c @ R.T + t_m - ref_c, axis=1) if len(src_c) else np.zeros(0)
    inl = resid < tau
    n_inl = int(inl.sum())
    ratio = float(n_inl / len(inl)) if len(inl) else 0.0
    src_m, ref_m = p.src_m.astype(np.float64), p.ref_m.astype(np.float64)
    # the overlap radius must exceed the sampling spacing, else aligned clouds look disjoint
    r_ov = max(float(cfg.data.matching_radius), 1.5 * median_spacing(ref_m), 1.5 * median_spacing(src_m))
    moved = src_m @ R.T + t_m
    d_src, _ = cKDTree(ref_m).query(moved, k=1, distance_upper_bound=r_ov)
    d_ref, _ = cKDTree(moved).query(ref_m, k=1, distance_upper_bound=r_ov)
    ov_src, ov_ref = float(np.mean(d_src < r_ov)), float(np.mean(d_ref < r_ov))
    theta_o = float(cfg.overlap.theta_o)
    src_o, ref_o = _np(pair["src_overlap"]).astype(np.float64), _np(pair["ref_overlap"]).astype(np.float64)
    sm = _support_margin(model, pair, src_c, ref_c, T_m, tau)
    success, confidence, status = _success(n_inl, sm.margin, ov_src)
    tiny = [f"{name} spans {extent * p.scale:.3g} model units" for name, extent in
            (("src", p.prep["src"]["extent"]), ("ref", p.prep["ref"]["extent"])) if extent * p.scale <= tau]
    if p.units_notes or tiny:
        # wrong units make every check meaningless (e.g. a cloud within the inlier radius gives
        # "inliers" for any pose): never call such a pair a success
        why = (f"{' and '.join(tiny)}, within the inlier radius {tau:g}: any pose looks consistent"
               if tiny else "the inputs fail the units check (see the warnings)")
        rest = "" if success else "; " + status.split(": ", 1)[-1]
        success, confidence, status = False, 0.0, f"likely failure: {why}{rest}"
    if not est.success:
        success, confidence = False, 0.0
        status = f"failed: the {estimator} estimator found no pose ({est.message or est.status_name})"
    elif est.status != 0:
        status += f" ({estimator}: {est.status_name}{', ' + est.message if est.message else ''})"
    if not info.trained:  # random weights can look "consistent" by chance: never call it a success
        success = False
        status = f"untrained model (checks: {status})"
    timings["diagnostics"] = time.perf_counter() - t0
    return RegisterResult(
        transform=T, src_corr_points=_to_user(src_c, p), ref_corr_points=_to_user(ref_c, p), corr_scores=scores,
        corr_inliers=inl, src_overlap_points=_to_user(_np(pair["src_points_c"]), p), src_overlap=src_o,
        ref_overlap_points=_to_user(_np(pair["ref_points_c"]), p), ref_overlap=ref_o,
        num_inliers=n_inl, inlier_ratio=ratio, num_competing_inliers=sm.num_competing,
        support_margin=sm.margin, estimated_overlap=ov_src, estimated_overlap_ref=ov_ref,
        predicted_overlap_src=float(np.mean(src_o > theta_o)) if len(src_o) else 0.0,
        predicted_overlap_ref=float(np.mean(ref_o > theta_o)) if len(ref_o) else 0.0,
        success=success, confidence=confidence, status=status, estimator=estimator,
        estimator_status=est.status_name, weights=info.weights,
        trained=info.trained, config_name=info.config_name, model_voxel_size=info.voxel_size, scale=p.scale,
        inlier_radius=tau / p.scale, overlap_radius=r_ov / p.scale,
        device=str(next(model.parameters()).device),
        src_points=_to_user(p.src_m, p), ref_points=_to_user(p.ref_m, p), preprocessing=p.prep,
        timings=timings, warnings=list(p.notes))


def _warn(messages: Iterable[str]) -> None:
    for msg in messages:
        warnings.warn(msg, OAAFormerWarning, stacklevel=3)


def _untrained_note(model) -> List[str]:
    if model.oaaformer_info.trained:
        return []
    return ["the model is UNTRAINED (random weights): the transform is meaningless; pass "
            "weights=<checkpoint.pth> for real results"]


def _get_model(model, weights, device):
    t0 = time.perf_counter()
    if model is None:
        model = load_model(weights, device=device)
    elif not hasattr(model, "oaaformer_info"):
        raise TypeError("register: model must come from oaaformer.load_model()")
    if model.training:
        model.eval()  # inference never runs in training mode (GT must not leak into the estimate)
    return model, time.perf_counter() - t0


def register(src, ref, weights=None, estimator: str = "fsr", voxel_size: Optional[float] = None,
             device=None, *, model: Optional[torch.nn.Module] = None, max_points: Optional[int] = None,
             seed: int = 0, max_superpoints: int = DEFAULT_MAX_SUPERPOINTS) -> RegisterResult:
    """Estimate the rigid transform that maps ``src`` onto ``ref``.

    Args:
        src, ref: ``(N, 3)`` arrays or tensors (extra columns dropped), Open3D point clouds, or
            file paths (.ply .pcd .xyz .txt .csv .npy .npz .pth KITTI .bin).
        weights: see :func:`load_model` (default: the bundled ``'scenes'`` weights).
        estimator: ``'fsr'`` (default), ``'lgr'``, ``'svd'`` or ``'ransac'``.
        voxel_size: the size in the inputs' units that should correspond to the model's voxel
            (the clouds are rescaled by ``model_voxel / voxel_size``; the returned transform is in
            input units). Default: the inputs are already in the model's units.
        device: ``'cpu'``, ``'cuda'`` or None (CUDA if available).
        model: a model from :func:`load_model` (skips loading; ``weights``/``device`` ignored).
        max_points: per-cloud cap after grid subsampling, an int >= 3 (default
            ``cfg.data.point_limit`` or 30000).
        seed: an int >= 0 that seeds the random cap (results are reproducible).
        max_superpoints: refuse (:class:`RegistrationInputError`, before the network runs) a
            cloud with more superpoints than this at the coarsest level (default 2048; the
            training clouds have a few hundred, and the coarse stage grows quadratically).

    Returns:
        :class:`RegisterResult`. Input problems the API fixed or suspects are also issued as
        :class:`OAAFormerWarning`.

    Raises:
        RegistrationInputError: identical clouds, too few points, more superpoints than
            ``max_superpoints``, bad estimator/voxel_size/device/max_points/seed.
        PointCloudError / PointCloudFileError / FileNotFoundError: unreadable or invalid input.
        WeightsNotAvailableError, CheckpointError: the weights cannot be used.
    """
    return register_many([(src, ref)], batch_size=1, weights=weights, estimator=estimator, voxel_size=voxel_size,
                         device=device, model=model, max_points=max_points, seed=seed,
                         max_superpoints=max_superpoints, _single=True)[0]


def register_many(pairs: Sequence, batch_size: int = 4, weights=None, estimator: str = "fsr",
                  voxel_size: Optional[float] = None, device=None, *, model: Optional[torch.nn.Module] = None,
                  max_points: Optional[int] = None, seed: int = 0,
                  max_superpoints: int = DEFAULT_MAX_SUPERPOINTS, _single: bool = False) -> List[RegisterResult]:
    """Register many pairs, ``batch_size`` pairs per network call.

    Args:
        pairs: sequence of ``(src, ref)`` tuples or ``{"src": ..., "ref": ...}`` dicts (each cloud
            any input :func:`register` accepts).
        batch_size: pairs stacked into one forward pass (B > 1 shares the backbone call; per-pair
            results equal those of :func:`register`).
        Other arguments as in :func:`register`.

    Returns:
        One :class:`RegisterResult` per pair, in order. ``timings["network"]`` is the batch's network
        time divided by its size (``network_batch`` the whole call).
    """
    from .data import collate
    estimator = _check_estimator(estimator)
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise RegistrationInputError(f"register_many: batch_size must be an int >= 1, got {batch_size!r}")
    _check_voxel_size(voxel_size)
    max_points = _check_count(max_points, "max_points", 3)
    seed = _check_count(seed, "seed", 0, default=0)
    max_superpoints = _check_count(max_superpoints, "max_superpoints", 1, default=DEFAULT_MAX_SUPERPOINTS)
    t_start = time.perf_counter()
    pairs = list(pairs)
    if not pairs:
        return []
    clouds = []
    t_prep: List[float] = []
    for i, item in enumerate(pairs):  # inputs first: a bad file is reported before a model loads
        if isinstance(item, dict):
            if "src" not in item or "ref" not in item:
                raise TypeError(f"register_many: pairs[{i}] dict needs keys 'src' and 'ref', got {sorted(item)}")
            s, r = item["src"], item["ref"]
        elif isinstance(item, (tuple, list)) and len(item) == 2:
            s, r = item
        else:
            raise TypeError(f"register_many: pairs[{i}] must be a (src, ref) pair or a dict, got {type(item).__name__}")
        t0 = time.perf_counter()
        clouds.append(_read_pair(s, r, "" if _single else f"[{i}]"))
        t_prep.append(time.perf_counter() - t0)
    model, t_model = _get_model(model, weights, device)
    cfg = model.cfg
    if max_points is None:
        max_points = max(int(cfg.data.point_limit or DEFAULT_MAX_POINTS), 3)
    prepared: List[_Prepared] = []
    for i, (s, r) in enumerate(clouds):
        t0 = time.perf_counter()
        prepared.append(_prepare_pair(s, r, cfg, voxel_size, max_points, seed, "" if _single else f"[{i}]",
                                      max_superpoints))
        t_prep[i] += time.perf_counter() - t0
        _warn(prepared[-1].notes)
    _warn(_untrained_note(model))
    results: List[RegisterResult] = []
    for start in range(0, len(prepared), batch_size):
        chunk = prepared[start:start + batch_size]
        t0 = time.perf_counter()
        batch = collate([{"src_points": p.src_m, "ref_points": p.ref_m} for p in chunk], cfg)
        t_collate = time.perf_counter() - t0
        t0 = time.perf_counter()
        with torch.inference_mode():
            out = model(batch, compute_gt=False, estimate=False)
        t_net = time.perf_counter() - t0
        outs = [out] if len(chunk) == 1 else out["pairs"]
        for j, (p, pair) in enumerate(zip(chunk, outs)):
            timings = {"model": t_model if start + j == 0 else 0.0, "preprocess": t_prep[start + j],
                       "collate": t_collate / len(chunk), "network": t_net / len(chunk)}
            if len(chunk) > 1:
                timings["network_batch"] = t_net
            with torch.inference_mode():
                res = _finish_pair(model, pair, p, estimator, timings)
            res.warnings.extend(_untrained_note(model))
            res.timings["total"] = (time.perf_counter() - t_start) if _single else sum(
                v for k, v in res.timings.items() if k != "network_batch")
            results.append(res)
    return results


# --------------------------------------------------------------------------------------- demo

def demo_pair(seed: int = 0) -> Dict[str, Any]:
    """The built-in synthetic object pair ``seed``: item ``seed`` of the fixed ``synthetic`` test
    benchmark (:func:`oaaformer.data.synthetic.benchmark_dataset`; ModelNet protocol, 70 % partial
    overlap, unit-sphere object units). Returns ``src_points``, ``ref_points`` ``(717, 3)`` and
    ``transform`` ``(4, 4)`` (src -> ref) as numpy arrays."""
    from .data.synthetic import benchmark_dataset
    ds = benchmark_dataset("synthetic")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < len(ds):
        raise RegistrationInputError(f"demo: seed must be an int in [0, {len(ds)}), got {seed!r}")
    item = ds[int(seed)]
    return {k: np.asarray(_np(item[k]), dtype=np.float64) for k in ("src_points", "ref_points", "transform")}


def demo_weights_name() -> str:
    """The weights ``oaaformer demo`` uses: bundled ``objects``, else the interim CPU-trained
    ``objects-tiny``, else ``"untrained"`` (labelled UNTRAINED in every output)."""
    have = bundled_weights()
    for name in (DEMO_WEIGHTS, DEMO_FALLBACK_WEIGHTS):
        if name in have:
            return name
    return UNTRAINED


def run_demo(seed: int = 0, estimator: str = "fsr", device="cpu", weights=None) -> Dict[str, Any]:
    """The ``oaaformer demo``: register a built-in pair, compare with its ground truth.

    Uses :func:`demo_weights_name` (bundled ``'objects'``, else the interim ``'objects-tiny'``,
    else an UNTRAINED model of the ``objects`` config with a warning). Returns ``result``, ``src``, ``ref``, ``gt_transform``, ``metrics``
    (``rre`` degrees, ``rte``, ``registered`` by the config's RR thresholds) and ``inlier_radius``.
    """
    from .metrics import transform_errors
    if weights is None:
        weights = demo_weights_name()
    model = load_model(weights, config=None if weights != UNTRAINED else BUNDLED[DEMO_WEIGHTS], device=device)
    pair = demo_pair(seed)
    res = register(pair["src_points"], pair["ref_points"], estimator=estimator, model=model)
    rre, rte = transform_errors(res.transform, pair["transform"])
    ev = model.cfg.eval
    metrics = {"rre": rre, "rte": rte, "rre_threshold": ev.rre_threshold, "rte_threshold": ev.rte_threshold,
               "registered": bool(rre < ev.rre_threshold and rte < ev.rte_threshold)}
    return {"result": res, "src": pair["src_points"], "ref": pair["ref_points"], "gt_transform": pair["transform"],
            "metrics": metrics, "inlier_radius": float(model.cfg.eval.inlier_radius)}


__all__ = ["register", "register_many", "load_model", "RegisterResult", "ModelInfo", "OAAFormerWarning",
           "RegistrationInputError", "WeightsNotAvailableError", "bundled_weights", "run_demo", "demo_pair",
           "as_points", "median_spacing", "demo_weights_name"]

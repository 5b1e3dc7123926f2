"""The evaluation loop: data -> model (cached) -> top-N -> estimator -> metrics -> summary."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from oaaformer.config import PROTOCOL_SECTIONS
from oaaformer.metrics import overlap_information_matrix

from .benchmarks import BENCHMARKS, BenchmarkSpec, build_dataset, get_benchmark
from .cache import OutputCache, code_fingerprint, data_fingerprint
from .errors import EvalError
from .pose import ESTIMATORS, SAMPLE_COUNTS, estimate, select_top
from .records import fpfh_record, item_record, model_record
from .scoring import pair_key3, pair_scene, score_pair, summarize

__all__ = ["EvalOptions", "run_evaluation", "METHODS", "default_out_path"]

METHODS = ("oaaformer", "fpfh")
PROG_NAME = "python -m oaaformer.eval"
ESTIMATOR_LABELS = {"svd": "weighted SVD", "lgr": "LGR", "fsr": "FSR"}  # ransac: estimator_label
# Config sections that cannot change the network's outputs (left out of the cache key).
_NON_MODEL_SECTIONS = (*PROTOCOL_SECTIONS, "train", "loss")


def estimator_label(estimator: str, pose_cfg) -> str:
    """Table label of ``estimator``; RANSAC names its iteration cap and any checkers, so a
    non-protocol run is never shown as the paper's RANSAC-50k."""
    if estimator != "ransac":
        return ESTIMATOR_LABELS[estimator]
    n = int(pose_cfg.ransac_iterations)
    label = f"RANSAC-{n // 1000}k" if n % 1000 == 0 else f"RANSAC-{n}"
    return label + (" + checkers" if pose_cfg.ransac_checkers else "")


@dataclass
class EvalOptions:
    """Everything ``python -m oaaformer.eval`` accepts (see its ``--help``)."""

    benchmark: str
    estimator: str | None = None  # None: cfg.pose.method
    samples: int = 5000
    rotated: bool = False
    data_root: str | None = None
    weights: str | None = None
    device: str | None = None  # None: cuda when available, else cpu
    max_pairs: int | None = None
    out: str | None = None
    cache_dir: str | None = None
    use_cache: bool = True
    method: str = "oaaformer"
    config: str | None = None  # preset name or YAML path; None: the benchmark's preset
    overrides: Sequence[str] = field(default_factory=tuple)
    progress: bool = True
    write_files: bool = True
    scenes: Sequence[str] | None = None  # 3dmatch / 3dlomatch: evaluate these scenes only
    benchmarks_dir: str | None = None  # 3dmatch / 3dlomatch: folder holding 3DMatch/ and 3DLoMatch/


def default_out_path(opts: EvalOptions, estimator: str) -> Path:
    rot = "-rot" if opts.rotated else ""
    return Path("eval_results") / f"{opts.benchmark}{rot}_{opts.method}_{estimator}_{opts.samples}.json"


def _validate(opts: EvalOptions) -> BenchmarkSpec:
    if opts.benchmark not in BENCHMARKS:
        raise EvalError(f"unknown benchmark {opts.benchmark!r}; expected one of {', '.join(BENCHMARKS)}")
    spec = get_benchmark(opts.benchmark)
    if opts.estimator is not None and opts.estimator not in ESTIMATORS:
        raise EvalError(f"unknown estimator {opts.estimator!r}; expected one of {', '.join(ESTIMATORS)}")
    if opts.samples not in SAMPLE_COUNTS:
        raise EvalError(f"--samples expected one of {', '.join(map(str, SAMPLE_COUNTS))}, got {opts.samples}")
    if opts.method not in METHODS:
        raise EvalError(f"unknown method {opts.method!r}; expected one of {', '.join(METHODS)}")
    if opts.method == "fpfh" and opts.estimator not in (None, "ransac", "fsr"):
        raise EvalError(
            f"--method fpfh runs with --estimator ransac or fsr, got {opts.estimator!r} "
            f"(FPFH correspondences have no patches for lgr and no confidences for svd)"
        )
    if opts.rotated and not spec.rotatable:
        raise EvalError(f"--rotated applies to 3dmatch and 3dlomatch only, got benchmark {opts.benchmark!r}")
    if (opts.scenes or opts.benchmarks_dir) and spec.protocol != "3dmatch":
        flag = "--scenes" if opts.scenes else "--benchmarks-dir"
        raise EvalError(f"{flag} applies to 3dmatch and 3dlomatch only, got benchmark {opts.benchmark!r}")
    if opts.benchmarks_dir and not Path(opts.benchmarks_dir).is_dir():
        raise EvalError(
            f"--benchmarks-dir {opts.benchmarks_dir!r} does not exist or is not a folder; pass the "
            f"folder holding 3DMatch/<scene>/gt.log and 3DLoMatch/<scene>/gt.log"
        )
    if opts.max_pairs is not None and opts.max_pairs < 1:
        raise EvalError(f"--max-pairs expected a positive integer, got {opts.max_pairs}")
    if spec.needs_data:
        if not opts.data_root:
            raise EvalError(f"benchmark {opts.benchmark} needs --data-root PATH (the dataset folder)")
        if not Path(opts.data_root).is_dir():
            raise EvalError(f"--data-root {opts.data_root!r} does not exist or is not a folder")
    return spec


def _load_config(opts: EvalOptions, spec: BenchmarkSpec):
    from oaaformer.config import load_config

    try:
        return load_config(opts.config or spec.config, *opts.overrides)
    except (ValueError, FileNotFoundError) as exc:
        raise EvalError(str(exc)) from None


def _move(obj, device):
    if hasattr(obj, "to") and hasattr(obj, "detach"):
        return obj.to(device)
    if isinstance(obj, dict):
        return {k: _move(v, device) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_move(v, device) for v in obj)
    return obj


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(
        total=total, desc=desc, unit="pair", file=sys.stderr, disable=not enabled, dynamic_ncols=True, smoothing=0.1
    )


def _git_sha() -> str | None:
    try:
        from oaaformer.io.checkpoint import git_sha

        return git_sha()
    except Exception:
        return None


class _ModelStage:
    """Builds the network only at the first cache miss (a fully cached re-run builds nothing)."""

    def __init__(self, choice, device: str, cfg, builder: Callable | None = None):
        self.choice, self.device, self.cfg = choice, device, cfg
        self.builder = builder
        self.model = None
        self.runs = 0
        self.build_s: float | None = None

    def ensure_model(self) -> float:
        """Build the model if needed; returns the seconds it took (0 when already built)."""
        if self.model is not None:
            return 0.0
        from .weights import build_eval_model

        t0 = time.perf_counter()
        self.model = (self.builder or build_eval_model)(self.choice, self.device)
        self.build_s = time.perf_counter() - t0
        return self.build_s

    def __call__(self, item) -> dict[str, np.ndarray]:
        import torch

        from oaaformer.data import collate

        self.ensure_model()
        batch = _move(collate([item], self.cfg, full_upsampling=False), self.device)
        with torch.no_grad():
            # GT (set A, overlap labels) only feeds PIR / POP; the correspondences never read it.
            # The pose is estimated afterwards by the requested estimator, not inside the model.
            out = self.model(batch, compute_gt="transform" in batch, estimate=False)
        if self.device.startswith("cuda"):
            torch.cuda.synchronize()
        self.runs += 1
        return model_record(out)


def _empty_record() -> dict[str, np.ndarray]:
    return {
        "src_corr_points": np.zeros((0, 3), np.float32),
        "ref_corr_points": np.zeros((0, 3), np.float32),
        "corr_scores": np.zeros((0,), np.float32),
    }


def _fpfh_stage(item, cfg) -> dict[str, np.ndarray]:
    from oaaformer.registration import fpfh_correspondences

    out = fpfh_correspondences(item["src_points"], item["ref_points"], cfg.backbone.init_voxel_size)
    src_corr, ref_corr, src_feats, ref_feats = out[:4]
    return fpfh_record(src_corr, ref_corr, src_feats, ref_feats)


def _pair_list_key(dataset) -> str | None:
    """A hash of the dataset's pair list (scene, ref, src), so that cached entries (stored by
    index) are never reused for another selection of pairs (--scenes, fragments added)."""
    pairs = getattr(dataset, "pairs", None)
    if not isinstance(pairs, list) or not pairs or not isinstance(pairs[0], dict) or "scene" not in pairs[0]:
        return None
    import hashlib

    text = ";".join(f"{r['scene']}/{r['ref_frame']}/{r['src_frame']}" for r in pairs)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _extra_data_dirs(opts: EvalOptions, cfg, spec: BenchmarkSpec) -> dict[str, str] | None:
    """Fingerprints of the data folders given outside --data-root (data.data_dir, data.metadata_dir,
    --benchmarks-dir): their files enter the cache key like the root's."""
    if not spec.needs_data:
        return None
    dirs = {"data_dir": cfg.data.data_dir, "metadata_dir": cfg.data.metadata_dir, "benchmarks_dir": opts.benchmarks_dir}
    out = {k: data_fingerprint(v) for k, v in dirs.items() if v and Path(v).is_dir()}
    return out or None


def _coverage_rows(coverage: dict[str, tuple], rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per scene: the benchmark's pairs, those whose fragments exist, and those evaluated (--max-pairs)."""
    done: dict[str, int] = {}
    for r in rows:
        done[r["scene"]] = done.get(r["scene"], 0) + 1
    return [
        {"scene": sc, "listed": listed, "available": kept, "evaluated": done.get(sc, 0)}
        for sc, (kept, listed) in coverage.items()
    ]


def _check_output_locations(opts: EvalOptions, out_path: Path, cache_root: Path) -> None:
    """Fail at once, not after the network ran, when the results or the cache cannot be written."""
    from oaaformer.io.outputs import OutputLocationError, check_writable_dir

    try:
        if getattr(opts, "write_files", True):
            if out_path.is_dir():
                raise OutputLocationError(f"--out {str(out_path)!r} is a folder, expected a .json file path")
            check_writable_dir(out_path.parent, f"--out {str(out_path)!r}", may_create=True)
        if opts.use_cache:
            check_writable_dir(cache_root, f"--cache-dir {str(cache_root)!r}", may_create=True)
    except OutputLocationError as exc:
        raise EvalError(str(exc)) from None


def run_evaluation(opts: EvalOptions, model_builder: Callable | None = None) -> dict[str, Any]:
    """Evaluate one (benchmark, method, estimator, #samples) setting.

    Args:
        opts: the options.
        model_builder: ``(WeightsChoice, device) -> nn.Module`` replacing the default builder (tests).
    Returns:
        The result dict written to JSON (``summary``, ``pairs``, ``timing``, ``cache``, config, ...).
    Raises:
        EvalError: bad input (one-line message).
    """
    import oaaformer
    from oaaformer.config import config_to_dict
    from oaaformer.device import resolve_device
    from oaaformer.errors import MissingExtraError, require_extra

    from .weights import choose_weights

    spec = _validate(opts)
    device = str(resolve_device(opts.device, None, EvalError, flag="--device"))
    cfg = _load_config(opts, spec)
    if opts.method == "fpfh" and not any(o.strip().startswith("pose.ransac_checkers") for o in opts.overrides):
        # the classical baseline: Open3D-style RANSAC with the edge-length and distance checkers
        # (--set pose.ransac_checkers=false for plain RANSAC)
        from oaaformer.config import apply_overrides

        cfg = apply_overrides(cfg, ["pose.ransac_checkers=true"])
    estimator = opts.estimator or cfg.pose.method
    if estimator not in ESTIMATORS:
        raise EvalError(f"config {cfg.name!r} sets pose.method={estimator!r}; expected one of {ESTIMATORS}")
    if opts.method == "fpfh" and estimator not in ("ransac", "fsr"):
        estimator = "ransac"
    if opts.method == "fpfh" or estimator == "ransac":  # before any work: Open3D is an extra
        try:
            require_extra("open3d", "--method fpfh" if opts.method == "fpfh" else "--estimator ransac")
        except MissingExtraError as exc:
            raise EvalError(str(exc)) from None
    is_synthetic = not spec.needs_data
    if opts.method == "oaaformer":
        choice = choose_weights(
            opts.weights,
            cfg,
            opts.benchmark,
            allow_untrained=is_synthetic,
            config_explicit=opts.config is not None,
            overrides=opts.overrides,
        )
        model_cfg = choice.model_cfg
    else:
        choice, model_cfg = None, cfg
    untrained = choice is not None and choice.untrained

    try:  # MissingExtraError: the KITTI ICP cache needs Open3D
        dataset = build_dataset(
            spec,
            opts.data_root,
            rotated=opts.rotated,
            data_cfg=cfg.data,
            scenes=opts.scenes,
            benchmarks_dir=opts.benchmarks_dir,
        )
    except (FileNotFoundError, ValueError, KeyError, OSError, MissingExtraError) as exc:
        raise EvalError(f"cannot open benchmark {opts.benchmark} under {opts.data_root!r}: {exc}") from None
    coverage = getattr(dataset, "coverage", None)
    if spec.protocol == "3dmatch" and len(dataset) == 0:
        where = Path(dataset.data_dir) / "test"
        raise EvalError(
            f"no {spec.title} pair has both fragments under {where} (expected "
            f"{where}/<scene>/cloud_bin_N.pth for the pairs of gt.log); pass --data-root (or "
            f"--set data.data_dir=...) pointing at the folder that holds test/<scene>/"
        )
    total = len(dataset)
    n = total if opts.max_pairs is None else min(total, opts.max_pairs)

    out_path = Path(opts.out) if opts.out else default_out_path(opts, estimator)
    cache_root = Path(opts.cache_dir) if opts.cache_dir else out_path.resolve().parent / ".eval_cache"
    _check_output_locations(opts, out_path, cache_root)
    model_dict = {k: v for k, v in config_to_dict(model_cfg).items() if k not in _NON_MODEL_SECTIONS}
    material = {
        "method": opts.method,
        "benchmark": opts.benchmark,
        "rotated": opts.rotated,
        "data_root": str(Path(opts.data_root).resolve()) if (opts.data_root and spec.needs_data) else None,
        "data_files": data_fingerprint(opts.data_root)
        if (opts.data_root and spec.needs_data and opts.use_cache)
        else None,
        "data_dirs": _extra_data_dirs(opts, cfg, spec) if opts.use_cache else None,
        "weights_sha256": None if choice is None else choice.sha256,
        "untrained_seed": model_cfg.train.seed if untrained else None,
        "pair_list": _pair_list_key(dataset),
        "config": model_dict if opts.method == "oaaformer" else {"voxel": cfg.backbone.init_voxel_size},
        "version": oaaformer.__version__,
        "code": code_fingerprint() if opts.method == "oaaformer" else code_fingerprint(("data", "ops", "registration")),
    }
    cache = OutputCache(cache_root, material, enabled=opts.use_cache)
    model_stage = _ModelStage(choice, device, model_cfg, model_builder) if opts.method == "oaaformer" else None
    keep_clouds = spec.protocol in ("modelnet", "synthetic-objects")
    use_scores = opts.method == "oaaformer"

    rows: list[dict[str, Any]] = []
    t_data: list[float] = []
    t_model: list[float] = []
    t_pose: list[float] = []
    cached_model_times: list[float] = []
    errors: list[tuple] = []
    bar = _progress(n, f"{opts.benchmark}{'-rot' if opts.rotated else ''} {opts.method}/{estimator}", opts.progress)
    try:
        for i in range(n):
            rec = cache.load(i)
            if rec is None:
                t0 = time.perf_counter()
                try:
                    item = dataset[i]
                    gt_arrays, meta = item_record(item, keep_clouds)
                    if spec.protocol == "synthetic-scenes" and "info" not in gt_arrays:
                        # no gt.info: build one from the GT overlap, so the 3DMatch RR protocol applies
                        gt_arrays["info"] = overlap_information_matrix(
                            item["src_points"],
                            item["ref_points"],
                            gt_arrays["transform_gt"],
                            model_cfg.data.matching_radius,
                        )
                except (FileNotFoundError, ValueError, KeyError, OSError) as exc:
                    raise EvalError(f"cannot read pair {i} of {opts.benchmark}: {exc}") from None
                if model_stage is not None:
                    model_stage.ensure_model()  # built once, outside the per-pair model time
                t1 = time.perf_counter()
                error = None
                try:
                    arrays = model_stage(item) if model_stage is not None else _fpfh_stage(item, cfg)
                except (RuntimeError, ValueError, IndexError) as exc:
                    # One broken pair must not end a long run: it counts as a failed registration
                    # (no correspondences, identity pose), is reported, and is not cached.
                    error = f"{'model' if model_stage is not None else 'fpfh'}: {type(exc).__name__}: {exc}"
                    arrays = _empty_record()
                t2 = time.perf_counter()
                arrays.update(gt_arrays)
                meta.update({"data_s": t1 - t0, "model_s": t2 - t1})
                if error is None:
                    cache.store(i, arrays, meta)
                else:
                    meta["error"] = error
                    errors.append((i, error))
                    bar.write(f"{PROG_NAME}: warning: pair {i}: {error.splitlines()[0][:200]}", file=sys.stderr)
                t_data.append(t1 - t0)
                t_model.append(t2 - t1)
            else:
                arrays, meta = rec
                cached_model_times.append(float(meta.get("model_s", float("nan"))))
            t3 = time.perf_counter()
            sel = select_top(arrays, opts.samples)
            try:
                T_est = estimate(estimator, sel, model_cfg.pose, use_scores=use_scores)
            except (RuntimeError, ValueError) as exc:  # a failed estimate is a failed registration
                T_est = np.eye(4)
                meta = {**meta, "error": f"{estimator}: {type(exc).__name__}: {exc}"}
                errors.append((i, meta["error"]))
                bar.write(f"{PROG_NAME}: warning: pair {i}: {meta['error'].splitlines()[0][:200]}", file=sys.stderr)
            t4 = time.perf_counter()
            t_pose.append(t4 - t3)
            row = {k: v for k, v in meta.items() if k not in ("data_s", "model_s")}
            if "scene" in row:
                row["scene_id"] = row.pop("scene")
            row.update(index=i, scene=pair_scene(meta, spec.protocol), key3=list(pair_key3(meta, i, spec.protocol)))
            row.update(score_pair(arrays, meta, sel, T_est, spec.protocol, model_cfg))
            row["pose_s"] = t4 - t3
            row["transform_est"] = np.asarray(T_est, np.float64).tolist()  # (4,4), frames fed to the model
            rows.append(row)
            bar.update(1)
    finally:
        bar.close()

    summary = summarize([{**r, "key3": tuple(r["key3"])} for r in rows], spec.protocol, model_cfg)

    def mean(v):
        v = [x for x in v if not math.isnan(x)]
        return float(np.mean(v)) if v else None

    if opts.method == "fpfh":
        label = f"FPFH + {estimator_label(estimator, model_cfg.pose)}"
    else:
        sw = model_cfg.model
        family = (
            "GeoTransformer" if not (sw.soft_matching or sw.overlap_detection or sw.linear_transformer) else "OAAFormer"
        )  # all three modules off is the GeoTr baseline
        label = f"{family} ({model_cfg.name}), {estimator_label(estimator, model_cfg.pose)}"
        if untrained:
            label += " [UNTRAINED (smoke mode)]"
    result: dict[str, Any] = {
        "benchmark": opts.benchmark,
        "benchmark_title": spec.title + ("-rot" if opts.rotated else ""),
        "protocol": spec.protocol,
        "rotated": opts.rotated,
        "method": opts.method,
        "method_label": label,
        "estimator": estimator,
        "samples": opts.samples,
        "device": device,
        "weights": None if choice is None else (str(choice.path) if choice.path else "UNTRAINED (smoke mode)"),
        "weights_source": None if choice is None else choice.source,
        "weights_sha256": None if choice is None else choice.sha256,
        "untrained": untrained,
        "config_name": model_cfg.name,
        "config": config_to_dict(model_cfg),
        "data_root": opts.data_root,
        "num_pairs_total": total,
        "partial": n < total,
        "max_pairs": opts.max_pairs,
        "version": oaaformer.__version__,
        "git_sha": _git_sha(),
        "scenes": list(opts.scenes) if opts.scenes else None,
        "coverage": _coverage_rows(coverage, rows) if coverage is not None else None,
        "summary": summary,
        "timing": {
            "data_s": mean(t_data),
            "model_s": mean(t_model),
            "pose_s": mean(t_pose),
            "cached_model_s": mean(cached_model_times),
            "model_build_s": model_stage.build_s if model_stage else None,
            "pose_total_s": float(np.sum(t_pose)) if t_pose else 0.0,
        },
        "errors": [{"index": i, "error": e} for i, e in errors],
        "cache": {**cache.stats(), "model_runs": model_stage.runs if model_stage else len(t_model)},
        "pairs": rows,
    }
    if opts.write_files:
        from .report import write_csv, write_json

        try:
            write_json(out_path, result)
            summary_csv, pairs_csv, scenes_csv = write_csv(out_path, result)
        except OSError as exc:
            raise EvalError(f"cannot write results to {str(out_path)!r}: {exc.strerror or exc}") from None
        result["outputs"] = {
            "json": str(out_path),
            "csv": str(summary_csv),
            "pairs_csv": str(pairs_csv),
            "scenes_csv": str(scenes_csv),
        }
    return result

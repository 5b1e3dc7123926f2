"""Self-describing, atomically written checkpoints, and state loading that explains mismatches.

A checkpoint is a ``torch.save``d dict::

    format="oaaformer-checkpoint", format_version=2,
    model:       state_dict (DDP ``module.`` prefixes stripped),
    content_sha256: parameter_hash(model), checked at every load,
    config:      oaaformer.config.config_to_dict(cfg), config_name,
    voxel_size, units, neighbor_limits      (what inference needs to prepare inputs),
    step, optimizer, scheduler, extra       (training state; None when not given),
    package_version, torch_version, git_sha, created (UTC ISO time)

It holds only tensors, numbers, strings, lists, tuples and dicts (:func:`save_checkpoint` turns
numpy values into tensors and python numbers and refuses other objects), so it loads with
``torch.load(weights_only=True)``. :func:`load_checkpoint` never unpickles anything else: a file
that names another global is refused, whatever wrote it. The one exception allowed is numpy's
numeric array pickle (through :mod:`.safe_pickle`), which format-1 checkpoints used for numpy's
RNG state. Format-1 checkpoints have no content hash and load without that check.
"""

from __future__ import annotations

import datetime as _dt
import functools
import hashlib
import os
import subprocess
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from .atomic import atomic_write
from .safe_pickle import UnsafeFileError, torch_load

FORMAT = "oaaformer-checkpoint"
FORMAT_VERSION = 2
HASH_KEY = "content_sha256"
PathLike = str | os.PathLike


class CheckpointError(ValueError):
    """A checkpoint file is missing pieces, corrupt or truncated."""


class UnsafeCheckpointError(CheckpointError, UnsafeFileError):
    """A checkpoint holds pickled objects other than plain data; it was refused, nothing ran."""


class CheckpointMismatchError(CheckpointError):
    """A checkpoint's weights do not fit the model (another config). ``.missing``, ``.unexpected``
    and ``.mismatched`` hold the offending keys."""

    def __init__(self, message: str, missing=(), unexpected=(), mismatched=()):
        super().__init__(message)
        self.missing = list(missing)
        self.unexpected = list(unexpected)
        self.mismatched = list(mismatched)


@functools.lru_cache(maxsize=1)
def git_sha() -> str | None:
    """Commit of the source tree the package runs from, or None (installed wheel, no git)."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5, check=False
        )
    except (OSError, subprocess.SubprocessError):
        return None
    sha = out.stdout.strip()
    return sha if out.returncode == 0 and len(sha) == 40 else None


def _unwrap(model) -> torch.nn.Module:
    # DistributedDataParallel / DataParallel keep the real model in .module
    while hasattr(model, "module") and isinstance(model.module, torch.nn.Module):
        model = model.module
    return model


def _strip_prefix(state: Mapping[str, Any], prefix: str = "module.") -> dict[str, Any]:
    if state and all(k.startswith(prefix) for k in state):
        return {k[len(prefix) :]: v for k, v in state.items()}
    return dict(state)


def parameter_hash(state: Mapping[str, Any]) -> str:
    """sha256 (hex) of a state dict's content: every entry in name order as its name, dtype, shape
    and raw bytes (non-tensor entries as their ``repr``). Independent of the device and of how
    ``torch.save`` lays the tensors out in the file."""
    digest = hashlib.sha256()
    for name in sorted(state, key=str):
        value = state[name]
        digest.update(str(name).encode("utf-8") + b"\0")
        if isinstance(value, torch.Tensor):
            t = value.detach().cpu().contiguous()
            digest.update(f"{t.dtype}{tuple(t.shape)}".encode("ascii") + b"\0")
            digest.update(t.reshape(-1).view(torch.uint8).numpy())
        else:
            digest.update(repr(value).encode("utf-8") + b"\0")
    return digest.hexdigest()


def _all_finite(t: torch.Tensor) -> bool:
    if t.device.type == "cpu" and t.dtype in (
        torch.float16,
        torch.float32,
        torch.float64,
        torch.complex64,
        torch.complex128,
    ):
        import numpy as np

        return bool(np.isfinite(t.detach().numpy()).all())  # one thread: no pool start-up per tensor
    return bool(torch.isfinite(t).all())


def non_finite_entries(state: Mapping[str, Any]) -> list:
    """Names of the floating-point tensors in ``state`` holding NaN or Inf, in state order."""
    return [
        name
        for name, v in state.items()
        if isinstance(v, torch.Tensor) and (v.is_floating_point() or v.is_complex()) and not _all_finite(v)
    ]


_PLAIN = (str, bytes, int, float, complex, bool, type(None), torch.Tensor, torch.dtype, torch.device, torch.Size)


def _plain(obj, where: str):
    """``obj`` with numpy arrays as tensors and numpy scalars as python numbers; anything that
    ``torch.load(weights_only=True)`` could not read back raises TypeError naming ``where``."""
    import numpy as np

    if isinstance(obj, np.generic) and obj.dtype.kind in "biufc":
        return obj.item()
    if isinstance(obj, _PLAIN):
        return obj
    if isinstance(obj, np.ndarray) and obj.dtype.kind in "biufc" and not obj.dtype.hasobject:
        return torch.from_numpy(np.array(obj, dtype=obj.dtype.newbyteorder("="), order="C"))
    if type(obj) is list:
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if type(obj) is tuple:
        return tuple(_plain(v, f"{where}[{i}]") for i, v in enumerate(obj))
    if type(obj) in (dict, OrderedDict):
        out = type(obj)()
        for k, v in obj.items():
            out[_plain(k, f"{where} key {k!r}")] = _plain(v, f"{where}[{k!r}]")
        return out
    raise TypeError(
        f"save_checkpoint: {where} is a {type(obj).__module__}.{type(obj).__qualname__}; a "
        f"checkpoint stores only tensors, numbers, strings, lists, tuples and dicts "
        f"(and numeric numpy arrays, stored as tensors)"
    )


def save_checkpoint(
    path: PathLike,
    model,
    cfg,
    *,
    step: int | None = None,
    optimizer=None,
    scheduler=None,
    extra: Mapping[str, Any] | None = None,
    neighbor_limits: Sequence[int] | None = None,
) -> Path:
    """Write a self-describing checkpoint atomically (temporary file in the same folder + rename).

    Args:
        path: destination file (parent folders are created).
        model: ``nn.Module`` (DDP-wrapped is fine) or a state dict.
        cfg: the :class:`oaaformer.config.Config` the model was built from.
        step: global training step (optimiser updates so far).
        optimizer, scheduler: objects with ``state_dict()`` (or already state dicts), optional.
        extra: anything else to store (epoch, best metric, RNG states from
            :func:`oaaformer.io.rng_state.capture_rng_state`, ...): tensors, numbers, strings,
            lists, tuples and dicts; numpy arrays are stored as tensors, numpy scalars as numbers.
        neighbor_limits: calibrated limits, when they are not already in ``cfg.backbone``.

    Returns:
        The path written. On any failure no file (partial or temporary) is left behind and an
        existing checkpoint at ``path`` is untouched.

    Raises:
        TypeError: bad ``model``/``cfg``, or state holding objects a checkpoint cannot store.
    """
    from oaaformer import __version__
    from oaaformer.config import Config, config_to_dict

    if not isinstance(cfg, Config):
        raise TypeError(f"save_checkpoint: cfg must be an oaaformer Config, got {type(cfg).__name__}")
    if isinstance(model, Mapping):
        state = _strip_prefix(model)
    elif isinstance(model, torch.nn.Module):
        state = _strip_prefix(_unwrap(model).state_dict())
    else:
        raise TypeError(f"save_checkpoint: model must be an nn.Module or a state dict, got {type(model).__name__}")
    limits = neighbor_limits if neighbor_limits is not None else cfg.backbone.neighbor_limits
    ckpt = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model": state,
        "config": config_to_dict(cfg),
        "config_name": cfg.name,
        "voxel_size": float(cfg.backbone.init_voxel_size),
        "units": cfg.data.units,
        "neighbor_limits": None if limits is None else [int(x) for x in limits],
        "step": None if step is None else int(step),
        "optimizer": optimizer.state_dict() if hasattr(optimizer, "state_dict") else optimizer,
        "scheduler": scheduler.state_dict() if hasattr(scheduler, "state_dict") else scheduler,
        "extra": dict(extra) if extra is not None else {},
        "package_version": __version__,
        "torch_version": str(torch.__version__),
        "git_sha": git_sha(),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    return write_checkpoint(path, ckpt)


def write_checkpoint(path: PathLike, ckpt: Mapping[str, Any]) -> Path:
    """Write a checkpoint dict (as :func:`load_checkpoint` returns it) in the current format,
    atomically: ``format_version`` becomes the current one and the content hash is computed afresh.
    Every other entry is stored as given, checked and converted as :func:`save_checkpoint` does
    (numpy arrays become tensors; pass RNG states through
    :func:`oaaformer.io.rng_state.plain_rng_state` first to keep their plain layout).

    Returns:
        The path written.
    """
    if not isinstance(ckpt, Mapping) or not isinstance(ckpt.get("model"), Mapping):
        raise TypeError(
            f"write_checkpoint: ckpt must be a checkpoint dict with a 'model' state dict, got {type(ckpt).__name__}"
        )
    out = {k: v for k, v in ckpt.items() if k != HASH_KEY}
    out["format"], out["format_version"] = FORMAT, FORMAT_VERSION
    out["extra"] = dict(out.get("extra") or {})
    out = {
        k: _plain(v, k if k in ("model", "optimizer", "scheduler", "extra") else f"ckpt[{k!r}]") for k, v in out.items()
    }
    out[HASH_KEY] = parameter_hash(out["model"])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, "wb", fsync=True) as fh:
        torch.save(out, fh)
    return path


def load_checkpoint(path: PathLike, map_location: str | torch.device | None = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`, without running code from the file.

    Also accepts a bare state dict or a ``{"model": state_dict}`` dict from other code; the
    descriptive fields are then None (``config`` None means "unknown config"). Only tensors,
    numbers, strings, lists, tuples, dicts and numeric numpy arrays are unpickled; a file naming
    any other global is refused (there is no fallback to an unrestricted load).

    Returns:
        The checkpoint dict, with at least ``model`` (state dict) and ``config`` (dict or None).

    Raises:
        FileNotFoundError: missing file.
        UnsafeCheckpointError: the file holds other pickled objects (nothing was run).
        CheckpointError: empty, truncated, corrupt (content hash mismatch), NaN/Inf parameters,
            or not a checkpoint at all.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"load_checkpoint: weights file {str(path)!r} does not exist")
    if path.is_dir():
        raise CheckpointError(f"load_checkpoint: {str(path)!r} is a directory, expected a checkpoint file")
    if path.stat().st_size == 0:
        raise CheckpointError(f"load_checkpoint: weights file {str(path)!r} is empty (0 bytes)")
    try:
        obj = torch_load(path, caller="load_checkpoint", what="a checkpoint", map_location=map_location, plain=False)
    except UnsafeFileError as exc:
        raise UnsafeCheckpointError(str(exc)) from None
    except ValueError as exc:  # corrupt zip, truncated pickle, a foreign file, ...
        raise CheckpointError(str(exc)) from None
    if isinstance(obj, Mapping) and obj.get("format") == FORMAT:
        if "model" not in obj:
            raise CheckpointError(f"load_checkpoint: {str(path)!r} has no 'model' entry (incomplete checkpoint)")
        out = dict(obj)
        _check_hash(path, out)
    elif isinstance(obj, Mapping) and isinstance(obj.get("model"), Mapping):
        out = dict(obj)
        out["model"] = _strip_prefix(obj["model"])
        out.setdefault("config", None)
    elif isinstance(obj, Mapping) and obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        out = {"model": _strip_prefix(obj), "config": None}
    else:
        raise CheckpointError(
            f"load_checkpoint: {str(path)!r} is not an oaaformer checkpoint (found a {type(obj).__name__}"
            f"{' with keys ' + str(sorted(map(str, obj))[:6]) if isinstance(obj, Mapping) else ''})"
        )
    bad = non_finite_entries(out["model"])
    if bad:
        shown = ", ".join(bad[:8]) + (f", ... ({len(bad) - 8} more)" if len(bad) > 8 else "")
        raise CheckpointError(f"load_checkpoint: checkpoint {str(path)!r} has non-finite values in {shown}")
    return out


def _check_hash(path: Path, ckpt: Mapping[str, Any]) -> None:
    stored = ckpt.get(HASH_KEY)
    if stored is None:
        if int(ckpt.get("format_version") or 0) >= 2:
            raise CheckpointError(
                f"load_checkpoint: checkpoint {str(path)!r} is corrupted: its content hash ({HASH_KEY}) is missing"
            )
        return  # format 1 predates the hash
    actual = parameter_hash(ckpt["model"])
    if not isinstance(stored, str) or stored != actual:
        raise CheckpointError(
            f"load_checkpoint: checkpoint {str(path)!r} is corrupted: content hash mismatch "
            f"(stored {str(stored)[:16]}..., parameters give {actual[:16]}...)"
        )


def describe_config(ckpt_or_cfg) -> str:
    """Short human label: ``'synthetic' (voxel 0.05 object, 3 stages)``."""
    if ckpt_or_cfg is None:
        return "unknown"
    if hasattr(ckpt_or_cfg, "backbone"):  # a Config
        name, voxel, units, stages = (
            ckpt_or_cfg.name,
            ckpt_or_cfg.backbone.init_voxel_size,
            ckpt_or_cfg.data.units,
            ckpt_or_cfg.backbone.num_stages,
        )
    else:
        cfg = ckpt_or_cfg.get("config") or {}
        if not cfg:
            return "unknown"
        name = cfg.get("name", "?")
        voxel = cfg.get("backbone", {}).get("init_voxel_size", "?")
        units = cfg.get("data", {}).get("units", "?")
        stages = cfg.get("backbone", {}).get("num_stages", "?")
    return f"{name!r} (voxel {voxel} {units}, {stages} stages)"


def load_state_checked(
    model: torch.nn.Module, state: Mapping[str, Any], *, model_config=None, checkpoint_config=None, max_listed: int = 8
) -> None:
    """Load weights into ``model`` strictly; on any mismatch raise a readable error.

    Args:
        model: the target module (DDP-wrapped is fine).
        state: a checkpoint dict from :func:`load_checkpoint` or a bare state dict.
        model_config: the model's Config for the message (default: ``model.cfg`` if present).
        checkpoint_config: the checkpoint's config (dict or Config) for the message when ``state``
            is a bare state dict (default: ``state["config"]`` of a checkpoint dict).

    Raises:
        CheckpointMismatchError: lists the missing, unexpected and shape-mismatched keys and names
            the checkpoint's config vs the model's.
    """
    target = _unwrap(model)
    ckpt = state if isinstance(state, Mapping) and "model" in state and isinstance(state["model"], Mapping) else None
    weights = _strip_prefix(ckpt["model"] if ckpt is not None else state)
    own = target.state_dict()
    missing = sorted(k for k in own if k not in weights)
    unexpected = sorted(k for k in weights if k not in own)
    mismatched = sorted(
        (k, tuple(weights[k].shape), tuple(own[k].shape))
        for k in own
        if k in weights and hasattr(weights[k], "shape") and tuple(weights[k].shape) != tuple(own[k].shape)
    )
    if missing or unexpected or mismatched:
        if model_config is None:
            model_config = getattr(target, "cfg", None)
        ckpt_cfg = checkpoint_config if checkpoint_config is not None else ckpt
        if isinstance(ckpt_cfg, Mapping) and "config" not in ckpt_cfg:
            ckpt_cfg = {"config": ckpt_cfg}  # a bare config dict

        def listing(items, fmt=str):
            shown = ", ".join(fmt(x) for x in items[:max_listed])
            return shown + (f", ... ({len(items) - max_listed} more)" if len(items) > max_listed else "")

        parts = []
        if missing:
            parts.append(f"{len(missing)} missing key(s) [{listing(missing)}]")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected key(s) [{listing(unexpected)}]")
        if mismatched:
            parts.append(
                f"{len(mismatched)} shape mismatch(es) "
                f"[{listing(mismatched, lambda m: f'{m[0]}: checkpoint {m[1]} vs model {m[2]}')}]"
            )
        raise CheckpointMismatchError(
            f"load_state_checked: the checkpoint (config {describe_config(ckpt_cfg)}) does not fit the "
            f"model (config {describe_config(model_config)}): "
            + "; ".join(parts)
            + ". Build the model from the checkpoint's own config (oaaformer.load_model(weights=...) does).",
            missing,
            unexpected,
            [m[0] for m in mismatched],
        )
    target.load_state_dict(weights, strict=True)

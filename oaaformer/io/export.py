"""Export a training checkpoint as compact inference weights (``oaaformer export-weights``).

The export is fp16, without the optimiser state, and records the run's position and RNG states,
so ``train --resume-weights`` can continue the run elsewhere. It can be split into parts small
enough to travel (``--split-mb``) and joined again (``--join``). ``protocol`` stores a preset's
current ``pose`` and ``eval`` sections (estimator radii, RR thresholds) instead of the run's, e.g.
after a radius was re-chosen on the validation split (tools/tune_pose.py); ``overrides`` store
inference settings chosen after training, e.g. the coarse matcher's temperature. The network
sections always stay the run's.

    oaaformer export-weights runs/objects/last.pth oaaformer/weights/objects.pth
    oaaformer export-weights runs/objects/last.pth out/objects --split-mb 15     # -> objects.pth.part*
    oaaformer export-weights --join out/objects oaaformer/weights/objects.pth
    oaaformer export-weights runs/scenes/last.pth scenes.pth --set coarse_matching.tau=0.03
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

__all__ = ["ExportError", "INFERENCE_SECTIONS", "with_inference_overrides", "export_weights", "join_parts"]

# config sections that only steer inference (no parameters depend on them): safe to re-choose
# after training, e.g. the coarse matcher's tau calibrated on the validation split (tools/tune_pose.py --set)
INFERENCE_SECTIONS = ("coarse_matching", "point_matching", "pose", "eval")

PathLike = str | Path


class ExportError(ValueError):
    """An export that cannot be made (a network setting to override, parts that do not match)."""


def with_inference_overrides(cfg, overrides: Sequence[str]):
    """``cfg`` with ``KEY=VALUE`` overrides applied, refusing keys outside :data:`INFERENCE_SECTIONS`."""
    from oaaformer.config.loader import apply_overrides

    for item in overrides:
        section = item.split("=", 1)[0].split(".", 1)[0]
        if section not in INFERENCE_SECTIONS:
            raise ExportError(
                f"export-weights: --set {item!r}: only inference settings can change after "
                f"training (sections {', '.join(INFERENCE_SECTIONS)}), got section {section!r}"
            )
    return apply_overrides(cfg, list(overrides))


def export_weights(
    src: PathLike,
    dest: PathLike,
    split_mb: float | None = None,
    protocol: str | None = None,
    overrides: Sequence[str] = (),
) -> Path:
    """Write the fp16 inference weights of checkpoint ``src`` to ``dest`` (``.pth`` added if missing).

    Args:
        src: a training checkpoint (``last.pth``, ``best.pth``) or any oaaformer checkpoint.
        dest: the output file, or with ``split_mb`` the prefix of its parts.
        split_mb: split the file into parts of at most this many MiB (``<dest>.pth.part<k>`` plus
            ``<dest>.pth.json`` holding the count and the sha256); None: one file.
        protocol: store this preset's ``pose`` and ``eval`` sections instead of the run's.
        overrides: ``KEY=VALUE`` inference settings to store (sections of :data:`INFERENCE_SECTIONS`).

    Returns:
        The written file (with ``split_mb``: the ``.json`` describing the parts).

    Raises:
        ExportError: an override outside the inference sections.
        CheckpointError / FileNotFoundError: ``src`` is not a readable checkpoint.
    """
    from oaaformer.config import config_from_dict, load_config, with_protocol_of
    from oaaformer.io.checkpoint import load_checkpoint, save_checkpoint
    from oaaformer.io.rng_state import plain_rng_state
    from oaaformer.models import build_model

    src, dest = Path(src), Path(dest)
    ckpt = load_checkpoint(src, map_location="cpu")
    if ckpt.get("config") is None:
        raise ExportError(
            f"export-weights: {str(src)!r} stores no config (a bare state dict); only "
            f"oaaformer checkpoints can be exported"
        )
    cfg = config_from_dict(ckpt["config"])
    if protocol:
        cfg = with_protocol_of(cfg, load_config(protocol))
    if overrides:
        cfg = with_inference_overrides(cfg, overrides)
    model = build_model(cfg)
    model.load_state_dict(ckpt["model"])
    model.half()  # inference weights: fp16 halves the size; load_state_dict casts back to fp32
    # the run's position and RNG states travel too, so `train --resume-weights` can continue the run
    # on another machine (only the optimiser state, 2x the model's size, stays behind)
    stored = ckpt.get("extra") or {}
    rng = plain_rng_state(stored["rng"]) if stored.get("rng") is not None else None  # older layouts too
    extra = {
        "exported_from": str(src),
        "train_state": stored.get("train_state"),
        "rng": rng,
        "init_weights": stored.get("init_weights"),
        "world_size": stored.get("world_size", 1),
        "dtype": "float16",
    }
    if "lr_schedule" in stored:  # absent: an older run whose schedule resumes the old way (trainer.py)
        extra["lr_schedule"] = stored["lr_schedule"]
    target = dest if dest.suffix == ".pth" else dest.with_name(dest.name + ".pth")
    target.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(target, model, cfg, step=ckpt.get("step"), extra=extra)
    data = target.read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    print(f"wrote {target} ({len(data) / 2**20:.1f} MiB, sha256 {digest[:16]}...)")
    if not split_mb:
        return target
    size = int(split_mb * 2**20)
    parts = [data[i : i + size] for i in range(0, len(data), size)]
    for k, part in enumerate(parts):
        target.with_name(f"{target.name}.part{k}").write_bytes(part)
    meta = target.with_name(f"{target.name}.json")
    meta.write_text(json.dumps({"parts": len(parts), "sha256": digest}))
    target.unlink()
    print(f"split into {len(parts)} parts of <= {split_mb} MiB")
    return meta


def join_parts(prefix: PathLike, dest: PathLike) -> Path:
    """Join the parts written by ``export_weights(..., split_mb=...)`` under ``prefix`` into ``dest``.

    Raises:
        ExportError: the joined bytes do not match the recorded sha256, or ``dest`` exists.
        FileNotFoundError: a part or the ``.json`` is missing.
    """
    prefix, dest = Path(prefix), Path(dest)
    base = prefix if prefix.suffix == ".pth" else prefix.with_name(prefix.name + ".pth")
    meta = json.loads(base.with_name(base.name + ".json").read_text())
    data = b"".join(base.with_name(f"{base.name}.part{k}").read_bytes() for k in range(meta["parts"]))
    if hashlib.sha256(data).hexdigest() != meta["sha256"]:
        raise ExportError(f"export-weights: the parts of {base} do not match the recorded sha256")
    if dest.exists():
        raise ExportError(f"export-weights: {dest} exists; remove it first")
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_bytes(data)
    print(f"joined {meta['parts']} parts into {dest}")
    return dest

#!/usr/bin/env python3
"""Turn a training checkpoint into bundled inference weights (fp16, no optimiser state), optionally
split into parts small enough to travel back from the GPU machine, and join such parts.

    python tools/export_weights.py runs/objects/last.pth oaaformer/weights/objects.pth
    python tools/export_weights.py runs/objects/last.pth $OUT/objects --split-mb 15   # -> objects.pth.part*
    python tools/export_weights.py --join out/objects oaaformer/weights/objects.pth
    python tools/export_weights.py runs/objects/last.pth oaaformer/weights/objects.pth --protocol synthetic

``--protocol PRESET`` stores that preset's current ``pose`` and ``eval`` sections (estimator radii,
RR thresholds) instead of the run's, e.g. after a radius was re-chosen on the validation split
(tools/tune_pose.py); the network sections always stay the run's. ``--set KEY=VALUE`` stores
inference settings chosen after training, e.g. the coarse matcher's temperature calibrated on the
validation split:

    python tools/export_weights.py runs/scenes/last.pth oaaformer/weights/scenes.pth --set coarse_matching.tau=0.03
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path


# config sections that only steer inference (no parameters depend on them): safe to re-choose
# after training, e.g. the coarse matcher's tau calibrated on the validation split (tools/tune_pose.py --set)
INFERENCE_SECTIONS = ("coarse_matching", "point_matching", "pose", "eval")


def with_inference_overrides(cfg, overrides):
    """``cfg`` with ``KEY=VALUE`` overrides applied, refusing keys outside INFERENCE_SECTIONS."""
    from oaaformer.config.loader import apply_overrides
    for item in overrides:
        section = item.split("=", 1)[0].split(".", 1)[0]
        if section not in INFERENCE_SECTIONS:
            raise SystemExit(f"export_weights: --set {item!r}: only inference settings can change after "
                             f"training (sections {', '.join(INFERENCE_SECTIONS)}), got section {section!r}")
    return apply_overrides(cfg, list(overrides))


def export(src: Path, dest: Path, split_mb: float | None, protocol: str | None = None,
           overrides=()) -> None:
    from oaaformer.config import config_from_dict, load_config, with_protocol_of
    from oaaformer.io.checkpoint import load_checkpoint, save_checkpoint
    from oaaformer.io.rng_state import plain_rng_state
    from oaaformer.models import build_model

    ckpt = load_checkpoint(src, map_location="cpu")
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
    stored = ckpt.get("extra", {})
    rng = plain_rng_state(stored["rng"]) if stored.get("rng") is not None else None  # older layouts too
    extra = {"exported_from": str(src), "train_state": stored.get("train_state"), "rng": rng,
             "init_weights": stored.get("init_weights"), "world_size": stored.get("world_size", 1),
             "dtype": "float16"}
    if "lr_schedule" in stored:  # absent: an older run whose schedule resumes the old way (trainer.py)
        extra["lr_schedule"] = stored["lr_schedule"]
    target = dest if dest.suffix == ".pth" else dest.with_name(dest.name + ".pth")
    target.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(target, model, cfg, step=ckpt.get("step"), extra=extra)
    data = target.read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    print(f"wrote {target} ({len(data) / 2**20:.1f} MiB, sha256 {digest[:16]}...)")
    if split_mb:
        size = int(split_mb * 2 ** 20)
        parts = [data[i:i + size] for i in range(0, len(data), size)]
        for k, part in enumerate(parts):
            target.with_name(f"{target.name}.part{k}").write_bytes(part)
        target.with_name(f"{target.name}.json").write_text(json.dumps({"parts": len(parts), "sha256": digest}))
        target.unlink()
        print(f"split into {len(parts)} parts of <= {split_mb} MiB")


def join(prefix: Path, dest: Path) -> None:
    base = prefix if prefix.suffix == ".pth" else prefix.with_name(prefix.name + ".pth")
    meta = json.loads(base.with_name(base.name + ".json").read_text())
    data = b"".join(base.with_name(f"{base.name}.part{k}").read_bytes() for k in range(meta["parts"]))
    if hashlib.sha256(data).hexdigest() != meta["sha256"]:
        sys.exit(f"export_weights: the parts of {base} do not match the recorded sha256")
    if dest.exists():
        sys.exit(f"export_weights: {dest} exists; remove it first")
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_bytes(data)
    print(f"joined {meta['parts']} parts into {dest}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source")
    p.add_argument("dest")
    p.add_argument("--split-mb", type=float, default=None)
    p.add_argument("--join", action="store_true", help="join <source>.pth.part* into dest")
    p.add_argument("--protocol", default=None, metavar="PRESET",
                   help="store this preset's pose and eval sections instead of the run's")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="store these inference settings (coarse_matching, point_matching, pose, eval), "
                        "e.g. coarse_matching.tau=0.03")
    a = p.parse_args()
    if a.join:
        join(Path(a.source), Path(a.dest))
    else:
        export(Path(a.source), Path(a.dest), a.split_mb, a.protocol, a.overrides)


if __name__ == "__main__":
    main()

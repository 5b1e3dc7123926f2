#!/usr/bin/env python
"""Is a checkpoint's coarse level alive? Spread and GT contrast of its coarse features.

For each checkpoint (or ``init:<config>`` for a fresh model, seed 0) one eval forward over two
training pairs of its config's synthetic data prints: the per-dimension spread of the coarse
features (``oaaformer.engine.diagnostics.coarse_feature_spread``; below 1e-3 = collapsed), and the
mean cosine of the GT superpoint pairs against all ref-src pairs (a trained coarse level makes GT
pairs clearly more similar). Not a test; results go to docs/benchmarks.md.

    python tools/feature_spread.py init:synthetic runs/objects4/last.pth oaaformer/weights/objects-tiny.pth
"""
from __future__ import annotations

import argparse
import tempfile

import torch


def load(spec: str):
    """``init:<config>`` (seed 0) or a checkpoint (its stored config and neighbour limits) ->
    ``(cfg, model)``."""
    import oaaformer
    from oaaformer.config import load_config
    from oaaformer.models import build_model
    if spec.startswith("init:"):
        cfg = load_config(spec.split(":", 1)[1])
        torch.manual_seed(0)
        return cfg, build_model(cfg)
    model = oaaformer.load_model(spec, device="cpu")
    return model.cfg, model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+", help="checkpoints / exported weights, or init:<config>")
    args = ap.parse_args()
    from oaaformer.config import apply_overrides
    from oaaformer.engine.diagnostics import coarse_feature_spread
    from oaaformer.engine.trainer import Trainer
    print("| model | coarse spread | GT-pair cosine | all-pair cosine |")
    print("|---|---:|---:|---:|")
    for spec in args.models:
        cfg, model = load(spec)
        cfg = apply_overrides(cfg, ["train.num_workers=0", "train.batch_size=2", "train.deterministic=false"])
        with tempfile.TemporaryDirectory() as run:
            trainer = Trainer(cfg, run, device="cpu", progress=False)
            batch = next(iter(trainer._loader(trainer.train_dataset, trainer.sampler, 2, 0)))
        model.eval()
        with torch.no_grad():
            out = model(batch, estimate=False, compute_gt=True)
        gt, everything = [], []
        for p in out["pairs"]:
            sim = p["ref_feats_c"] @ p["src_feats_c"].t()
            idx = p["gt_node_corr_indices"]
            gt.append(sim[idx[:, 0], idx[:, 1]].mean())
            everything.append(sim.mean())
        print(f"| {spec} | {float(coarse_feature_spread(out)):.4f} | {float(torch.stack(gt).mean()):.3f} | "
              f"{float(torch.stack(everything).mean()):.3f} |", flush=True)


if __name__ == "__main__":
    main()

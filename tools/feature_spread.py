#!/usr/bin/env python
"""Is a checkpoint's coarse level alive? Spread and GT contrast of its coarse features.

For each checkpoint (or ``init:<config>`` for a fresh model, seed 0) one eval forward over two
training pairs of its config's synthetic data (or, ``--pairs real``, the real 3DMatch sample pairs)
prints: the per-dimension spread of the coarse features
(``oaaformer.engine.diagnostics.coarse_feature_spread``; below 1e-3 = collapsed), the mean cosine
of the GT superpoint pairs against all ref-src pairs (a trained coarse level makes GT pairs clearly
more similar), and the top-1 retrieval rate of GT partners beside its chance level. Not a test;
results go to docs/benchmarks.md.

    python tools/feature_spread.py init:synthetic runs/objects4/last.pth oaaformer/weights/objects-tiny.pth
    python tools/feature_spread.py --pairs real init:tiny-scenes runs/tiny-scenes/last.pth   # real 3DMatch pairs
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


def real_batch(cfg, names=None):
    """The real 3DMatch pairs of the sample data (``tools/_common.data_root``; only the folders
    ``names`` if given), voxelised at the config's first voxel size like the benchmark fragments,
    collated into one batch."""
    import sys
    from pathlib import Path

    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _common import data_root, real_pairs
    from oaaformer.data.collate import collate
    from oaaformer.data.synthetic_geometry import voxel_barycentres
    v = cfg.backbone.init_voxel_size
    items = [{"src_points": voxel_barycentres(pair["src_points"], v).astype(np.float32),
              "ref_points": voxel_barycentres(pair["ref_points"], v).astype(np.float32),
              "transform": pair["transform"]} for pair in real_pairs(names=names)]
    if not items:
        raise SystemExit(f"feature_spread: no real pairs under {data_root()}")
    return collate(items, cfg)


def train_batch(cfg):
    """Two training pairs of the config's (synthetic) data."""
    from oaaformer.engine.trainer import Trainer
    with tempfile.TemporaryDirectory() as run:
        trainer = Trainer(cfg, run, device="cpu", progress=False)
        return next(iter(trainer._loader(trainer.train_dataset, trainer.sampler, 2, 0)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+", help="checkpoints / exported weights, or init:<config>")
    ap.add_argument("--pairs", choices=("train", "real"), default="train",
                    help="two training pairs of the model's config, or the real 3DMatch sample pairs")
    ap.add_argument("--real-pairs", nargs="+", metavar="FOLDER",
                    help="with --pairs real: only these pair folders (e.g. those no training crop came from)")
    args = ap.parse_args()
    from oaaformer.config import apply_overrides
    from oaaformer.engine.diagnostics import coarse_feature_spread
    print("| model | pairs | coarse spread | GT-pair cosine | all-pair cosine | GT top-1 | chance |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for spec in args.models:
        cfg, model = load(spec)
        cfg = apply_overrides(cfg, ["train.num_workers=0", "train.batch_size=2", "train.deterministic=false"])
        batch = train_batch(cfg) if args.pairs == "train" else real_batch(cfg, args.real_pairs)
        model.eval()
        with torch.no_grad():
            out = model(batch, estimate=False, compute_gt=True)
        gt, everything, top1, chance = [], [], [], []
        for p in out["pairs"]:
            sim = p["ref_feats_c"] @ p["src_feats_c"].t()
            idx = p["gt_node_corr_indices"]
            gt.append(sim[idx[:, 0], idx[:, 1]].mean())
            everything.append(sim.mean())
            # top-1 retrieval: for each ref superpoint with a GT partner, is its most similar src
            # superpoint one of them? chance = positives per such ref superpoint / src superpoints
            positive = torch.zeros_like(sim, dtype=torch.bool)
            positive[idx[:, 0], idx[:, 1]] = True
            rows = positive.any(1)
            top1.append(positive[rows].gather(1, sim[rows].argmax(1, keepdim=True)).float().mean())
            chance.append(positive[rows].float().mean())
        mean = lambda xs: float(torch.stack(xs).mean())  # noqa: E731
        print(f"| {spec} | {args.pairs} | {float(coarse_feature_spread(out)):.4f} | {mean(gt):.3f} | "
              f"{mean(everything):.3f} | {mean(top1):.3f} | {mean(chance):.3f} |", flush=True)


if __name__ == "__main__":
    main()

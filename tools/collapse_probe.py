#!/usr/bin/env python
"""Where along the coarse level do the superpoint features collapse? Spread per stage.

For each model (checkpoint / exported weights, or ``init:<config>``) one forward over two training
pairs of its config, one pair at a time, records the per-dimension spread of the L2-normalised
superpoint features after each stage: the backbone's coarse output, the transformer's input
projection, every self / cross block, the output projection. This is the measure training logs
as ``coarse_spread`` (``oaaformer.engine.diagnostics``; below 1e-3 = collapsed), taken at every
stage, so a collapse can be placed: in the backbone, or in the attention blocks mixing tokens.
Also prints, per block (``H<i>``), the mean attention entropy over the keys relative to a uniform
distribution's (1.0 = every query attends to all keys equally). Not a test; results go to
docs/benchmarks.md.

    python tools/collapse_probe.py init:synthetic runs/c4e4/step40.pth
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from feature_spread import load  # noqa: E402


def spread(x: torch.Tensor) -> float:
    """Per-dimension std of the L2-normalised rows of ``x (n, d)``, averaged over d."""
    return float(F.normalize(x.float(), dim=1).std(dim=0).mean())


def probe(model, batch) -> dict:
    """stage name -> list of spreads (one per cloud and call); ``attn:<block>`` -> relative entropies."""
    records: dict = {}
    hooks = []

    def keep(name):
        def hook(module, args, out):
            out = out[0] if isinstance(out, tuple) else out
            if out.dim() == 2:
                records.setdefault(name, []).append(spread(out))
        return hook

    tr = model.transformer
    hooks.append(tr.in_proj.register_forward_pre_hook(
        lambda module, args: records.setdefault("backbone", []).append(spread(args[0]))))
    hooks.append(tr.in_proj.register_forward_hook(keep("in_proj")))
    current = ["?"]
    for i, (kind, layer) in enumerate(zip(tr.blocks, tr.layers)):
        hooks.append(layer.register_forward_pre_hook(lambda m, a, name=f"{i}:{kind}": current.__setitem__(0, name)))
        hooks.append(layer.register_forward_hook(keep(f"{i}:{kind}")))
    hooks.append(tr.out_proj.register_forward_hook(keep("out_proj")))
    hooks.append(tr.out_proj.register_forward_pre_hook(lambda m, a: current.__setitem__(0, "post:")))  # overlap head
    original = F.softmax

    def softmax_entropy(x, dim=None, *a, **k):  # attention maps go through F.softmax over the keys
        y = original(x, dim=dim, *a, **k)
        if y.dim() >= 3 and dim in (-1, y.dim() - 1) and y.shape[-1] > 1:
            h = -(y.float().clamp_min(1e-12).log() * y.float()).sum(-1).mean()
            records.setdefault(f"H{current[0].split(':')[0]}", []).append(float(h) / math.log(y.shape[-1]))
        return y

    model.eval()
    try:
        F.softmax = softmax_entropy
        with torch.no_grad():
            out = model(batch, compute_gt=False, estimate=False)
    finally:
        F.softmax = original
        for h in hooks:
            h.remove()
    records["output"] = [spread(out[k]) for k in ("ref_feats_c", "src_feats_c")]
    return records


def training_pairs(cfg, count: int = 2) -> list:
    """The first ``count`` training pairs of the config's data, each collated alone (batch 1)."""
    import tempfile

    from oaaformer.data import collate
    from oaaformer.engine.trainer import Trainer
    with tempfile.TemporaryDirectory() as run:
        dataset = Trainer(cfg, run, device="cpu", progress=False).train_dataset
        return [collate([dataset[i]], cfg) for i in range(count)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+", help="checkpoints / exported weights, or init:<config>")
    args = ap.parse_args()
    for spec in args.models:
        cfg, model = load(spec)
        rows = {}
        for batch in training_pairs(cfg):  # one pair at a time: the per-pair (unpadded) path
            for name, values in probe(model, batch).items():
                rows.setdefault(name, []).extend(values)
        print(f"{spec}: " + "  ".join(f"{k} {sum(v) / len(v):.4f}" for k, v in rows.items() if v))


if __name__ == "__main__":
    main()

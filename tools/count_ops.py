#!/usr/bin/env python
"""Dispatched aten ops of one training step (forward, loss, backward), counted on the CPU with a
dispatch mode: what bounds GPU training when each op is a small kernel launch. Not a test.

    python tools/count_ops.py --config synthetic --batch-size 4
    python tools/count_ops.py --config tiny --batch-size 2 backbone.neighbor_limits=[12,16,20]
    python tools/count_ops.py --config synthetic --batch-size 4 --gpu-path

``--gpu-path`` counts the ops a CUDA step dispatches where the CPU path differs
(``oaaformer/modules/device_strategy.py``: one padded embedding pass, fused log-sum-exps).
"""

from __future__ import annotations

import argparse
import collections
import tempfile

from torch.utils._python_dispatch import TorchDispatchMode


class _Count(TorchDispatchMode):
    def __init__(self, counts, phase):
        super().__init__()
        self.counts, self.phase = counts, phase

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.counts[self.phase[0]] += 1
        return func(*args, **(kwargs or {}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="synthetic")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--gpu-path", action="store_true")
    ap.add_argument("overrides", nargs="*")
    a = ap.parse_args()
    if a.gpu_path:
        from oaaformer.modules import device_strategy

        device_strategy.CACHE_FRIENDLY_DEVICES.clear()
    from oaaformer.config import apply_overrides, load_config
    from oaaformer.engine.trainer import Trainer

    cfg = apply_overrides(
        load_config(a.config),
        list(a.overrides) + ["train.num_workers=0", f"train.batch_size={a.batch_size}", "train.deterministic=false"],
    )
    counts, phase = collections.Counter(), ["forward"]
    with tempfile.TemporaryDirectory() as run:
        trainer = Trainer(cfg, run, device="cpu", progress=False)
        batch = next(iter(trainer._loader(trainer.train_dataset, trainer.sampler, a.batch_size, 0)))
        trainer.model.train()
        with _Count(counts, phase):
            out = trainer.model(batch)
            phase[0] = "loss"
            losses = trainer.compute_loss(out, batch, trainer.cfg)
            phase[0] = "backward"
            losses["loss"].backward()
    total = sum(counts.values())
    path = "GPU path" if a.gpu_path else "CPU path"
    print(
        f"# {a.config}, batch {a.batch_size}, {path}: {total} aten ops per training step "
        f"(forward {counts['forward']}, loss {counts['loss']}, backward {counts['backward']}); "
        f"{total / a.batch_size:.0f} per pair"
    )


if __name__ == "__main__":
    main()

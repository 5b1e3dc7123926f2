#!/usr/bin/env python
"""Dispatched aten ops of one training step (forward, loss, backward), or of one inference forward
per stage, counted on the CPU with a dispatch mode: what bounds GPU work when each op is a small
kernel launch. Not a test.

    python tools/count_ops.py --config synthetic --batch-size 4
    python tools/count_ops.py --config tiny --batch-size 2 backbone.neighbor_limits=[12,16,20]
    python tools/count_ops.py --config synthetic --batch-size 4 --gpu-path
    python tools/count_ops.py --inference --gpu-path            # bundled indoor, redkitchen 5 -> 0

``--gpu-path`` counts the ops a CUDA step dispatches where the CPU path differs
(``oaaformer/modules/device_strategy.py``: one padded embedding pass, fused log-sum-exps; with
``--inference`` also the exact structure embedding, the torch KPConv/pooling the GPU runs, and
a CUDA graph replay counted as one launch plus its copies).

``--inference`` counts one eval forward (``--weights``, default the bundled ``indoor``) on a real
pair, per stage, and the ops among them that wait for the device on a GPU (``.item()``,
``nonzero``, boolean indexing and other outputs whose size depends on the data): each such wait
empties the GPU's queue, so the launches after it are no longer hidden behind running kernels.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import tempfile

import torch
from torch.utils._python_dispatch import TorchDispatchMode

# ops whose result the host needs before it can go on (a device -> host wait on a GPU)
SYNCING_OPS = {
    "aten._local_scalar_dense.default",
    "aten.nonzero.default",
    "aten.masked_select.default",
    "aten.repeat_interleave.Tensor",
    "aten._unique2.default",
    "aten.unique_consecutive.default",
    "aten.unique_dim.default",
    "aten.is_nonzero.default",
    "aten.equal.default",
}


class _Count(TorchDispatchMode):
    def __init__(self, counts, phase):
        super().__init__()
        self.counts, self.phase = counts, phase
        self.paused = False  # inside a CUDA graph replay: its kernels are not dispatched one by one

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if not self.paused:
            self.counts[self.phase[0]] += 1
        return func(*args, **(kwargs or {}))


def _count_graph_replays(mode: _Count) -> None:
    """Make ``GraphCache`` (``oaaformer/modules/cuda_graphs.py``) behave on the CPU as on a GPU:
    its work runs eagerly with the counting paused, and counts as what a replay dispatches (the
    input copies, the replay and the output copy)."""
    from oaaformer.modules import cuda_graphs

    def replay(self, *inputs):
        mode.paused = True
        try:
            out = self.fn(*inputs)
        finally:
            mode.paused = False
        mode.counts[mode.phase[0]] += len(inputs) + 2
        return out

    cuda_graphs.GraphCache.applies = staticmethod(lambda *inputs: cuda_graphs.cuda_graphs_enabled())
    cuda_graphs.GraphCache.__call__ = replay


class _CountSyncs(_Count):
    """Ops per phase, and per phase and op name the ones that wait for the device."""

    def __init__(self, counts, phase, syncs):
        super().__init__(counts, phase)
        self.syncs = syncs

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = str(func)
        boolean_index = name == "aten.index.Tensor" and any(
            isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in args[1]
        )
        if (name in SYNCING_OPS or boolean_index) and not self.paused:
            self.syncs[(self.phase[0], "boolean index" if boolean_index else name)] += 1
        return super().__torch_dispatch__(func, types, args, kwargs)


def count_inference(a) -> None:
    """Ops and device waits of one eval forward per stage (see the module docstring)."""
    import numpy as np

    import oaaformer
    from oaaformer.data import collate
    from oaaformer.io import read_points

    from sample_data import fragment

    model = oaaformer.load_model(a.weights, device="cpu")
    if a.gpu_path:
        from oaaformer.modules.kpconv import blocks, kpconv

        model.transformer.embedding.table = "off"
        kpconv.KPConv._use_fused = lambda self, s_feats: False
        blocks._fused_ok = lambda x: False
    scene, src, ref = a.pair.split(":")
    item = {
        "src_points": np.asarray(read_points(fragment(scene, int(src))), np.float32),
        "ref_points": np.asarray(read_points(fragment(scene, int(ref))), np.float32),
        "transform": np.eye(4),
    }
    batch = collate([item], model.cfg)
    counts, syncs, phase = collections.Counter(), collections.Counter(), ["other"]

    @contextlib.contextmanager
    def stage(name):
        outer, phase[0] = phase[0], name
        try:
            yield
        finally:
            phase[0] = outer

    model._stage = stage
    with torch.no_grad():
        model(batch)  # warm-up: lazily built tables and caches
        counts.clear()
        mode = _CountSyncs(counts, phase, syncs)
        if a.gpu_path:
            _count_graph_replays(mode)
        with mode:
            out = model(batch)
    path = "GPU path" if a.gpu_path else "CPU path"
    print(
        f"# inference, {a.weights or 'indoor'}, {a.pair}, {path}: {sum(counts.values())} aten ops, "
        f"{sum(syncs.values())} device waits; {int(out['coarse_matches'].shape[0])} coarse matches, "
        f"{int(out['corr_scores'].shape[0])} correspondences\n"
    )
    print("| stage | ops | device waits |")
    print("|---|---:|---:|")
    for name in dict.fromkeys(["backbone", "coarse", "fine", "estimator", *counts]):
        waits = sum(v for (p, _), v in syncs.items() if p == name)
        print(f"| {name} | {counts[name]} | {waits} |")
    print("\n| stage | waiting op | count |")
    print("|---|---|---:|")
    for (p, op), v in sorted(syncs.items(), key=lambda kv: -kv[1]):
        print(f"| {p} | {op} | {v} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="synthetic")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--gpu-path", action="store_true")
    ap.add_argument("--inference", action="store_true", help="one eval forward per stage instead of a training step")
    ap.add_argument("--weights", default=None, help="--inference: weights (default: the bundled indoor)")
    ap.add_argument(
        "--pair",
        default="7-scenes-redkitchen:5:0",
        help="--inference: SCENE:SRC:REF, fragments of the 3DMatch test data (default 7-scenes-redkitchen:5:0)",
    )
    ap.add_argument("overrides", nargs="*")
    a = ap.parse_args()
    if a.gpu_path:
        from oaaformer.modules import device_strategy

        device_strategy.CACHE_FRIENDLY_DEVICES.clear()
    if a.inference:
        count_inference(a)
        return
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

"""The bf16 autocast path that GPU training and validation take (trainer ``train.amp``), exercised
with CPU autocast so CI catches ops without bf16 kernels (e.g. the estimators' SVD/LU) and
precision loss where float32 is required."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import oaaformer
from oaaformer.data import SyntheticPairs, collate
from oaaformer.engine.trainer import Trainer
from oaaformer.metrics import transform_errors


def _bf16(self):
    return torch.autocast(device_type="cpu", dtype=torch.bfloat16)


class _Pairs(torch.utils.data.Dataset):
    def __init__(self, items):
        self.items = items

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


@pytest.mark.parametrize("batch_size", [1, 2])  # 2: the padded per-batch layers under bf16
def test_bf16_training_steps_run_and_validation_follows(tmp_path, monkeypatch, pair_items, batch_size):
    monkeypatch.setattr(Trainer, "_autocast", _bf16)
    cfg = oaaformer.load_config(
        "tiny",
        "backbone.neighbor_limits=[13,23,32]",
        "train.num_workers=0",
        "train.iterations_per_epoch=2",
        "train.val_max_pairs=2",
        f"train.batch_size={batch_size}",
    )
    data = _Pairs(pair_items[:2])
    trainer = Trainer(
        cfg, tmp_path / "run", train_dataset=data, val_dataset=data, progress=False, checkpoint_every=10**6
    )
    trainer.log_every = 1
    state = trainer.fit(epochs=1)  # two pairs, then a validation with the estimator
    assert state.global_step == 2 // batch_size and len(state.history) == 1
    metrics = state.history[0]
    for key in ("loss", "coarse", "fine", "overlap", "RRE", "RTE", "IR"):
        assert np.isfinite(metrics[key]), (key, metrics)
    assert all(torch.isfinite(p).all() for p in trainer.model.parameters())


@pytest.mark.parametrize("method", ["lgr", "fsr", "svd"])
def test_bf16_inference_runs_every_estimator_in_float32(method):
    """Under a caller's bf16 autocast the estimators still get float32 (SVD/LU have no bf16
    kernels) and return proper rotations. Weights trained in float32 lose some pairs under bf16
    (measured: LGR registers 4 of these 8 pairs vs 6 in float32), which is why validation, eval and
    the API run in float32; here bf16 must keep at least half of float32's successes."""
    model = oaaformer.load_model("objects-tiny", device="cpu")
    ds = SyntheticPairs("objects", "normal", num_pairs=8, seed=11, split="test")
    ok = {"fp32": 0, "bf16": 0}
    for i in range(len(ds)):
        item = ds[i]
        batch = collate([item], model.cfg)
        T_gt = np.asarray(item["transform"], np.float64)
        for mode in ok:
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode == "bf16"):
                out = model(batch, method=method)
            T = out["transform"].double().numpy()
            assert out["transform"].dtype == torch.float32
            np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)
            assert np.linalg.det(T[:3, :3]) > 0
            rre, rte = transform_errors(T, T_gt)
            ok[mode] += int(rre < 5.0 and rte < 0.1)
    assert ok["bf16"] >= ok["fp32"] / 2, ok

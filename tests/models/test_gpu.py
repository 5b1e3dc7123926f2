"""CPU and CUDA forwards agree within float tolerance (runs only where a CUDA device exists)."""

from __future__ import annotations

import pytest
import torch

import oaaformer


@pytest.mark.gpu
@pytest.mark.parametrize(
    "overrides", [(), ("model.soft_matching=false", "model.overlap_detection=false", "model.linear_transformer=false")]
)
def test_cpu_and_cuda_forward_agree(make_batch, overrides):
    cfg = oaaformer.load_config("tiny", "backbone.neighbor_limits=[12, 16, 20]", *overrides)
    torch.manual_seed(0)
    model = oaaformer.build_model(cfg).eval()
    batch = make_batch([0, 1], cfg)
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    with torch.no_grad():
        cpu = model(batch, estimate=False)
        gpu = model.to("cuda")(batch, estimate=False)  # the model moves the batch itself
    for pc, pg in zip(cpu["pairs"], gpu["pairs"]):
        assert pg["ref_feats_c"].device.type == "cuda"
        for key in ("ref_feats_c", "src_feats_c", "ref_overlap", "src_overlap"):
            torch.testing.assert_close(pg[key].cpu(), pc[key], rtol=1e-4, atol=1e-4)
        # coarse matches: the same set up to float near-ties (top-k order may differ); the
        # Sinkhorn output of every common match agrees
        rows_c = {tuple(m): i for i, m in enumerate(pc["coarse_matches"].tolist())}
        rows_g = {tuple(m): i for i, m in enumerate(pg["coarse_matches"].cpu().tolist())}
        assert len(rows_c.keys() ^ rows_g.keys()) <= 0.01 * max(1, len(rows_c))
        common = sorted(rows_c.keys() & rows_g.keys())
        assert len(common) > 0
        ic = torch.tensor([rows_c[k] for k in common])
        ig = torch.tensor([rows_g[k] for k in common])
        torch.testing.assert_close(pg["matching_scores"].cpu()[ig], pc["matching_scores"][ic], rtol=1e-3, atol=1e-3)
        # correspondences: same set up to float ties at the thresholds
        ref_c = set(zip(pc["ref_corr_indices"].tolist(), pc["src_corr_indices"].tolist()))
        ref_g = set(zip(pg["ref_corr_indices"].cpu().tolist(), pg["src_corr_indices"].cpu().tolist()))
        assert len(ref_c ^ ref_g) <= 0.01 * max(1, len(ref_c))
    # training step on CUDA: losses finite and the backward runs
    model.train()
    out = model(batch)
    losses = oaaformer.compute_loss(out, {**batch, "transform": batch["transform"].cuda()}, cfg)
    losses["loss"].backward()
    assert all(torch.isfinite(v) for v in losses.values())


@pytest.mark.gpu
@pytest.mark.parametrize("method", ["lgr", "fsr", "svd"])
def test_cuda_inference_with_each_estimator_matches_cpu(method):
    """Trained weights, eval forward + estimator on CUDA vs CPU: the same pose to float noise."""

    from oaaformer.data import SyntheticPairs, collate
    from oaaformer.metrics import transform_errors

    item = SyntheticPairs("objects", "normal", num_pairs=1, seed=11, split="test")[0]
    poses = {}
    for device in ("cpu", "cuda"):
        model = oaaformer.load_model("objects-tiny", device=device)
        with torch.no_grad():
            out = model(collate([item], model.cfg), method=method)
        assert out["transform"].device.type == device
        poses[device] = out["transform"].double().cpu().numpy()
    rre, rte = transform_errors(poses["cuda"], poses["cpu"])
    assert rre < 0.5 and rte < 0.01, (rre, rte)


@pytest.mark.gpu
def test_cuda_training_fit_with_bf16_and_validation(tmp_path, pair_items):
    """The trainer's GPU path end to end: bf16 autocast steps, float32 validation, checkpoints."""
    import numpy as np

    from oaaformer.engine.trainer import Trainer

    class Pairs(torch.utils.data.Dataset):
        def __len__(self):
            return 2

        def __getitem__(self, i):
            return pair_items[i]

    cfg = oaaformer.load_config(
        "tiny",
        "backbone.neighbor_limits=[13,23,32]",
        "train.num_workers=0",
        "train.iterations_per_epoch=2",
        "train.val_max_pairs=2",
    )
    trainer = Trainer(cfg, tmp_path / "run", device="cuda", train_dataset=Pairs(), val_dataset=Pairs(), progress=False)
    state = trainer.fit(epochs=1)
    assert state.global_step == 2 and np.isfinite(state.history[0]["loss"])
    assert (tmp_path / "run" / "last.pth").is_file() and (tmp_path / "run" / "best.pth").is_file()

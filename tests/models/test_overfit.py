"""The tiny model overfits one synthetic object pair on CPU: the loss falls by a large factor and
the pair then registers (eval mode, estimate from predicted matches only) with RRE < 5 deg."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

import oaaformer
from oaaformer.data import SyntheticPairs, collate

STEPS = 120
TIME_LIMIT_S = 150  # ~30 s on 2 idle cores; ~80 s on the loaded shared machine


def rre_deg(T, T_gt):
    c = (np.trace(T[:3, :3].T @ T_gt[:3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


@pytest.mark.slow
def test_tiny_overfits_one_pair():
    cfg = oaaformer.load_config("tiny", "backbone.neighbor_limits=[12, 16, 20]")
    item = SyntheticPairs(kind="objects", num_pairs=1, seed=0, split="train")[0]
    batch = collate([item], cfg)
    torch.manual_seed(0)
    model = oaaformer.build_model(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    model.eval()
    with torch.no_grad():
        before = model(batch)
    T_gt = batch["transform"][0].double().numpy()
    model.train()
    losses, t0 = [], time.perf_counter()
    for _ in range(STEPS):
        out = model(batch)
        loss = oaaformer.compute_loss(out, batch, cfg)
        opt.zero_grad()
        loss["loss"].backward()
        opt.step()
        losses.append({k: float(v.detach()) for k, v in loss.items()})
    elapsed = time.perf_counter() - t0
    first = losses[0]
    last = {k: np.mean([l[k] for l in losses[-10:]]) for k in first}
    # the total cannot fall much below ~0.45: with the reference's unmasked log-sum-exp the circle
    # loss of a perfect embedding is about 2 log(#superpoints) / gamma
    assert last["loss"] < first["loss"] / 2.5, (first, last)
    assert last["fine"] < first["fine"] / 2.5, (first, last)
    assert last["overlap"] < first["overlap"] / 10, (first, last)
    model.eval()
    with torch.no_grad():
        after = model({k: v for k, v in batch.items() if k != "transform"})  # no GT in sight
    assert rre_deg(after["transform"].double().numpy(), T_gt) < 5.0
    assert rre_deg(before["transform"].double().numpy(), T_gt) > 5.0  # it was not registered before
    assert elapsed < TIME_LIMIT_S, f"{STEPS} steps took {elapsed:.0f} s"

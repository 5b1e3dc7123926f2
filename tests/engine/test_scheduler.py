"""Learning-rate schedules (GeoTransformer's plus the synthetic presets' warm-up) against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from oaaformer.config import load_config
from oaaformer.engine.trainer import build_scheduler


def _lrs(*overrides, steps_per_epoch=10, iterations=25, base=1e-4):
    cfg = load_config("tiny", f"train.lr={base}", *overrides)
    opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=cfg.train.lr)
    sched = build_scheduler(opt, cfg, steps_per_epoch)
    lrs = []
    for _ in range(iterations):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    return lrs


def test_step_schedule_decays_once_per_epoch():
    lrs = _lrs("train.scheduler=step", "train.lr_decay=0.5", "train.lr_decay_steps=1", "train.warmup_steps=0")
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-4)
    assert lrs[10] == pytest.approx(5e-5) and lrs[20] == pytest.approx(2.5e-5)


def test_step_schedule_with_warmup_ramps_linearly_then_decays():
    lrs = _lrs("train.scheduler=step", "train.lr_decay=0.5", "train.warmup_steps=4", "train.warmup_factor=0.2")
    # iteration i < 4: 0.2 + 0.8 * i / 4 of the base lr
    assert [x / 1e-4 for x in lrs[:5]] == pytest.approx([0.2, 0.4, 0.6, 0.8, 1.0])
    assert lrs[9] == pytest.approx(1e-4) and lrs[10] == pytest.approx(5e-5)


def test_cosine_warmup_reaches_the_minimum_at_the_last_iteration():
    lrs = _lrs(
        "train.scheduler=cosine_warmup",
        "train.warmup_steps=5",
        "train.warmup_factor=0.1",
        "train.min_lr_factor=0.1",
        "train.max_iterations=25",
        iterations=26,
    )
    assert lrs[0] == pytest.approx(1e-5) and lrs[5] == pytest.approx(1e-4)
    mid = 5 + 10  # halfway through the 20 cosine iterations
    assert lrs[mid] == pytest.approx(1e-4 * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 0.5))))
    assert lrs[25] == pytest.approx(1e-5)


@pytest.mark.parametrize("override", ["train.warmup_steps=-1", "train.warmup_factor=0", "train.warmup_factor=1.5"])
def test_bad_warmup_settings_are_refused(override):
    with pytest.raises(ValueError, match="warmup"):
        _lrs(override)

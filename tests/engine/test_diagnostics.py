"""The coarse-feature collapse check (engine/diagnostics.py) against hand-built features."""

import torch
import torch.nn.functional as F

from oaaformer.engine.diagnostics import COLLAPSE_SPREAD, coarse_feature_spread, collapse_message


def _pair(ref, src):
    return {"ref_feats_c": ref, "src_feats_c": src}


def test_spread_of_identical_features_is_zero_and_warns():
    same = F.normalize(torch.ones(6, 8), dim=1)
    spread = coarse_feature_spread(_pair(same, same[:4]))
    assert float(spread) == 0.0
    message = collapse_message(float(spread), 4e-4)
    assert "collapsed" in message and "train.warmup_steps=100" in message and "4.0e-04" in message
    warmed = collapse_message(float(spread), 4e-4, warmup_steps=100)
    assert "longer warm-up" in warmed and "now 100" in warmed and "lower train.lr" in warmed


def test_spread_is_the_mean_per_dimension_std_over_clouds():
    torch.manual_seed(0)
    a, b = F.normalize(torch.randn(10, 8), dim=1), F.normalize(torch.randn(7, 8), dim=1)
    c, d = F.normalize(torch.randn(5, 8), dim=1), F.normalize(torch.randn(1, 8), dim=1)  # d: one superpoint
    want = torch.stack([a.std(0).mean(), b.std(0).mean(), c.std(0).mean()]).mean()
    got = coarse_feature_spread({"pairs": [_pair(a, b), _pair(c, d)]})
    torch.testing.assert_close(got, want)
    assert float(got) > COLLAPSE_SPREAD and collapse_message(float(got), 1e-4) is None
    assert coarse_feature_spread(_pair(d, d)) is None

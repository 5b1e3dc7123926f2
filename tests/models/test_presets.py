"""Every shipped preset loads and builds; the tiny presets keep their parent's scale."""

import pytest

import oaaformer
from oaaformer.config.loader import available_presets


@pytest.mark.parametrize("name", available_presets())
def test_preset_builds(name):
    cfg = oaaformer.load_config(name)
    assert cfg.name == name
    model = oaaformer.build_model(cfg)
    assert sum(p.numel() for p in model.parameters()) > 0


@pytest.mark.parametrize("tiny, parent", [("tiny", "synthetic"), ("tiny-scenes", "synthetic-scenes")])
def test_tiny_presets_keep_the_parent_scale(tiny, parent):
    t, p = oaaformer.load_config(tiny), oaaformer.load_config(parent)
    assert t.data.dataset == p.data.dataset
    assert t.backbone.init_voxel_size == p.backbone.init_voxel_size
    assert t.backbone.num_stages == p.backbone.num_stages
    n_tiny = sum(x.numel() for x in oaaformer.build_model(t).parameters())
    n_parent = sum(x.numel() for x in oaaformer.build_model(p).parameters())
    assert n_tiny < n_parent / 10

"""tools/export_weights.py: inference settings stored with the weights (--set)."""
import pytest


@pytest.fixture(scope="module")
def tool(load_tool):
    return load_tool("export_weights")


@pytest.fixture()
def tiny_checkpoint(tmp_path):
    from oaaformer.config import load_config
    from oaaformer.io.checkpoint import save_checkpoint
    from oaaformer.models import build_model
    cfg = load_config("tiny")
    return save_checkpoint(tmp_path / "run.pth", build_model(cfg), cfg, step=12), cfg


def test_set_stores_inference_settings_and_keeps_the_network(tool, tiny_checkpoint, tmp_path):
    from oaaformer.io.checkpoint import load_checkpoint
    src, cfg = tiny_checkpoint
    assert cfg.coarse_matching.tau != 0.03
    tool.export(src, tmp_path / "out.pth", None, overrides=["coarse_matching.tau=0.03", "pose.acceptance_radius=0.2"])
    out, run = load_checkpoint(tmp_path / "out.pth", map_location="cpu"), load_checkpoint(src, map_location="cpu")
    assert out["config"]["coarse_matching"]["tau"] == 0.03
    assert out["config"]["pose"]["acceptance_radius"] == 0.2
    for section in ("backbone", "coarse", "fine", "model"):
        assert out["config"][section] == run["config"][section], section
    assert out["step"] == 12 and out["model"].keys() == run["model"].keys()


def test_set_refuses_network_settings(tool, tiny_checkpoint, tmp_path):
    src, _ = tiny_checkpoint
    with pytest.raises(SystemExit, match="only inference settings.*section 'backbone'"):
        tool.export(src, tmp_path / "out.pth", None, overrides=["backbone.init_dim=32"])
    assert not (tmp_path / "out.pth").exists()

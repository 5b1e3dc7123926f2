"""oaaformer.io.export: fp16 inference weights that keep the network and the run's position,
inference settings stored with them (--set), refusals, and split parts joined bit for bit."""

import json

import pytest
import torch


@pytest.fixture()
def tiny_checkpoint(tmp_path):
    from oaaformer.config import load_config
    from oaaformer.io.checkpoint import save_checkpoint
    from oaaformer.models import build_model

    cfg = load_config("tiny")
    torch.manual_seed(0)
    return save_checkpoint(tmp_path / "run.pth", build_model(cfg), cfg, step=12), cfg


def test_set_stores_inference_settings_and_keeps_the_network(tiny_checkpoint, tmp_path):
    from oaaformer.io.checkpoint import load_checkpoint
    from oaaformer.io.export import export_weights

    src, cfg = tiny_checkpoint
    assert cfg.coarse_matching.tau != 0.03
    export_weights(src, tmp_path / "out.pth", overrides=["coarse_matching.tau=0.03", "pose.acceptance_radius=0.2"])
    out, run = load_checkpoint(tmp_path / "out.pth", map_location="cpu"), load_checkpoint(src, map_location="cpu")
    assert out["config"]["coarse_matching"]["tau"] == 0.03
    assert out["config"]["pose"]["acceptance_radius"] == 0.2
    for section in ("backbone", "coarse", "fine", "model"):
        assert out["config"][section] == run["config"][section], section
    assert out["step"] == 12 and out["model"].keys() == run["model"].keys()
    # fp16 values: the run's weights rounded to half precision
    for key, value in run["model"].items():
        if value.is_floating_point():
            assert out["model"][key].dtype == torch.float16, key
            torch.testing.assert_close(out["model"][key], value.half(), rtol=0, atol=0, msg=key)
    assert out["extra"]["dtype"] == "float16" and out["extra"]["exported_from"] == str(src)


def test_set_refuses_network_settings(tiny_checkpoint, tmp_path):
    from oaaformer.io.export import ExportError, export_weights

    src, _ = tiny_checkpoint
    with pytest.raises(ExportError, match="only inference settings.*section 'backbone'"):
        export_weights(src, tmp_path / "out.pth", overrides=["backbone.init_dim=32"])
    assert not (tmp_path / "out.pth").exists()


def test_split_parts_join_to_the_same_bytes(tiny_checkpoint, tmp_path):
    from oaaformer.io.export import ExportError, export_weights, join_parts

    src, _ = tiny_checkpoint
    whole = export_weights(src, tmp_path / "whole")
    assert whole == tmp_path / "whole.pth"
    meta = export_weights(src, tmp_path / "parts" / "w", split_mb=0.25)
    info = json.loads(meta.read_text())
    parts = sorted((tmp_path / "parts").glob("w.pth.part*"))
    assert info["parts"] == len(parts) > 1 and not (tmp_path / "parts" / "w.pth").exists()
    assert all(p.stat().st_size <= 0.25 * 2**20 for p in parts)
    joined = join_parts(tmp_path / "parts" / "w", tmp_path / "joined.pth")
    # the checkpoint records its creation time, so compare the loaded content with a fresh export
    from oaaformer.io.checkpoint import load_checkpoint

    a, b = load_checkpoint(joined), load_checkpoint(whole)
    assert a["model"].keys() == b["model"].keys() and all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    with pytest.raises(ExportError, match="exists"):
        join_parts(tmp_path / "parts" / "w", joined)
    damaged = bytearray(parts[0].read_bytes())
    damaged[-1] ^= 0xFF
    parts[0].write_bytes(bytes(damaged))
    with pytest.raises(ExportError, match="do not match the recorded sha256"):
        join_parts(tmp_path / "parts" / "w", tmp_path / "other.pth")

"""Importing official GeoTransformer weights (oaaformer.io.geotransformer_weights, `oaaformer
import-weights`): a checkpoint in the official layout, written from the official model (random
weights), converts, loads through the project's loaders and gives the official model's outputs;
wrong files are refused with a readable message; train --init-weights keeps the shared weights."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import oaaformer
from oaaformer.cli import main as cli
from oaaformer.io.geotransformer_weights import (
    GeoTransformerWeightsError,
    convert_state_dict,
    detect_preset,
    init_config,
    load_shared_weights,
    map_key,
)


@pytest.fixture(scope="module")
def official_3dmatch(geotransformer_official, tmp_path_factory):
    """The official 3DMatch model (random weights, eval mode) and its checkpoint in the official
    trainer's layout (``{'epoch', 'iteration', 'model'}``)."""
    exp = geotransformer_official.experiment("3dmatch")
    model = exp.build_model(seed=1).eval()
    path = tmp_path_factory.mktemp("geotr") / "geotransformer-3dmatch.pth.tar"
    torch.save({"epoch": 40, "iteration": 1000, "model": model.state_dict()}, path)
    return exp, model, path


def _pair(shared_data):
    d = shared_data / "3dmatch" / "pairs" / "regtr_redkitchen_0_5"
    ref = torch.load(d / "cloud_bin_0.pth", weights_only=False).astype(np.float32)
    src = torch.load(d / "cloud_bin_5.pth", weights_only=False).astype(np.float32)
    T = np.asarray(json.loads((d / "gt.json").read_text())["T_source_to_target"], np.float64)
    c = ref.mean(0)
    src_in_ref = src @ T[:3, :3].T.astype(np.float32) + T[:3, 3].astype(np.float32)
    return ref[np.linalg.norm(ref - c, axis=1) < 0.7], src[np.linalg.norm(src_in_ref - c, axis=1) < 0.7], T


def test_key_map_is_by_name():
    assert map_key("backbone.encoder2_1.KPConv.weights", 4) == "backbone.encoder.1.0.kpconv.weights"
    assert (
        map_key("backbone.encoder1_2.unary_shortcut.norm.norm.bias", 4)
        == "backbone.encoder.0.1.unary_shortcut.norm.bias"
    )
    assert map_key("backbone.encoder3_3.norm_conv.norm.weight", 4) == "backbone.encoder.2.2.norm_conv.weight"
    assert map_key("backbone.decoder3.mlp.weight", 4) == "backbone.decoder.0.mlp.weight"
    assert map_key("backbone.decoder2.mlp.weight", 5) == "backbone.decoder.2.mlp.weight"
    assert map_key("backbone.decoder1.mlp.weight", 3) == "backbone.decoder.1.mlp.weight"
    assert (
        map_key("transformer.transformer.layers.4.attention.attention.proj_p.bias", 4)
        == "transformer.layers.4.attention.proj_p.bias"
    )
    assert map_key("transformer.transformer.layers.1.attention.norm.weight", 4) == "transformer.layers.1.norm.weight"
    assert map_key("transformer.transformer.layers.1.output.norm.weight", 4) == "transformer.layers.1.norm_out.weight"
    assert map_key("transformer.transformer.layers.0.output.expand.bias", 4) == "transformer.layers.0.expand.bias"
    assert map_key("transformer.embedding.embedding.div_term", 4) is None
    assert map_key("optimal_transport.alpha", 4) == "optimal_transport.alpha"


@pytest.mark.parametrize("preset", ["3dmatch", "kitti", "modelnet"])
def test_every_official_key_maps_and_the_preset_is_detected(geotransformer_official, preset):
    official = geotransformer_official.experiment(preset).build_model(seed=0).state_dict()
    assert detect_preset(official) == preset
    state, cfg = convert_state_dict(official)
    model = oaaformer.build_model(cfg)
    model.load_state_dict(state, strict=True)  # nothing missing, nothing left over
    assert len(state) == len(official) - 1  # only the sinusoid frequencies (recomputed) are dropped
    for key, value in official.items():
        new = map_key(key, cfg.backbone.num_stages)
        if new is not None:
            assert torch.equal(state[new], value), key


def test_import_cli_loads_and_gives_the_official_outputs(
    official_3dmatch, geotransformer_official, shared_data, tmp_path, capsys
):
    exp, official, src_file = official_3dmatch
    dst = tmp_path / "geotr.pth"
    assert cli(["import-weights", str(src_file), str(dst)]) == 0
    assert "3dmatch" in capsys.readouterr().out
    ckpt = torch.load(dst, weights_only=True)  # self-describing and safe to read
    assert ckpt["config"]["model"] == {
        **ckpt["config"]["model"],
        "soft_matching": False,
        "overlap_detection": False,
        "linear_transformer": False,
    }
    assert ckpt["extra"]["imported_from"]["iteration"] == 1000
    model = oaaformer.load_model(dst, device="cpu")
    ref, src, T = _pair(shared_data)
    limits = [38, 36, 36, 38]
    import dataclasses

    cfg = dataclasses.replace(model.cfg, backbone=dataclasses.replace(model.cfg.backbone, neighbor_limits=limits))
    batch = oaaformer.data.collate([{"ref_points": ref, "src_points": src, "transform": T}], cfg)
    data = {k: batch[k] for k in ("points", "lengths", "neighbors", "subsampling", "upsampling", "features")}
    data.update(transform=batch["transform"][0], batch_size=1)
    with torch.no_grad():
        out = model(batch)
        with geotransformer_official.helper.cpu_only():
            want = official(data)
    matches = torch.stack([want["ref_node_corr_indices"], want["src_node_corr_indices"]], 1)
    # the same superpoint matches; both sides order them by a float32 score, and two scores a few
    # ulps apart can trade places between builds, so the order is not compared
    assert out["coarse_matches"].shape == matches.shape
    assert sorted(map(tuple, out["coarse_matches"].tolist())) == sorted(map(tuple, matches.tolist()))
    assert out["ref_corr_points"].shape == want["ref_corr_points"].shape
    torch.testing.assert_close(out["ref_feats_c"], want["ref_feats_c"], rtol=0, atol=1e-4)
    torch.testing.assert_close(out["transform"], want["estimated_transform"], rtol=0, atol=1e-4)


def test_refusals_are_readable(official_3dmatch, geotransformer_official, tmp_path, capsys):
    _, official, _ = official_3dmatch
    state = official.state_dict()
    with pytest.raises(GeoTransformerWeightsError, match="levels.*kitti"):
        convert_state_dict(state, "kitti")
    broken = {k: v for k, v in state.items() if k != "transformer.out_proj.bias"}
    broken["backbone.decoder2.mlp.weight"] = torch.zeros(3, 3)
    with pytest.raises(GeoTransformerWeightsError, match=r"shape mismatch.*decoder2.*missing key.*out_proj\.bias"):
        convert_state_dict(broken)
    with pytest.raises(GeoTransformerWeightsError, match="no 'backbone.encoder"):
        convert_state_dict({"foo": torch.zeros(1)})
    # a file that needs a global outside weights_only's allow-list is not unpickled
    unsafe = tmp_path / "unsafe.pth.tar"
    import argparse

    torch.save({"model": state, "cfg": argparse.Namespace(lr=1e-4)}, unsafe)
    assert cli(["import-weights", str(unsafe), str(tmp_path / "o.pth")]) == 2
    err = capsys.readouterr().err
    assert "weights_only=True" in err and not (tmp_path / "o.pth").exists()


def test_init_weights_keeps_shared_weights_and_starts_the_modules_fresh(official_3dmatch, tmp_path):
    _, official, src_file = official_3dmatch
    dst = tmp_path / "geotr.pth"
    assert cli(["import-weights", "--preset", "3dmatch", str(src_file), str(dst)]) == 0
    ckpt = oaaformer.io.load_checkpoint(dst)
    full = oaaformer.build_model(init_config(oaaformer.load_config("3dmatch")))
    before = {k: v.clone() for k, v in full.state_dict().items()}
    fresh = load_shared_weights(full, ckpt)
    assert fresh and all(k.startswith(("overlap_head.", "ltm.")) for k in fresh)
    now = full.state_dict()
    for k in fresh:
        assert torch.equal(now[k], before[k])
    for k, v in ckpt["model"].items():
        assert torch.equal(now[k], v), k
    # without the stored kernel points the model cannot take them: a readable refusal
    with pytest.raises(GeoTransformerWeightsError, match="kernel points"):
        load_shared_weights(oaaformer.build_model(oaaformer.load_config("3dmatch")), ckpt)

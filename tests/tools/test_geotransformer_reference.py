"""tools/geotransformer_reference.py: the loader of the official GeoTransformer code (the parity
tests' oracle and the benchmarks' peer): its stand-ins for packages that are not installed and
the benchmarks' ``load_reference`` / ``Reference.collate``."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch


@pytest.fixture(scope="module")
def tool(load_tool):
    return load_tool("geotransformer_reference")


def test_ply_stand_in_reads_the_kernel_disposition(tool, geotransformer_reference):
    path = geotransformer_reference / "geotransformer" / "modules" / "kpconv" / "dispositions" / "k_015_center_3D.ply"
    pts = tool.read_binary_ply(path).points
    assert pts.shape == (15, 3) and pts.dtype == np.float64
    assert np.abs(pts[0]).max() < 1e-12  # 'center': the first kernel point is the centre
    try:
        import open3d
    except Exception:  # Open3D absent or broken: the shape check above is what is left
        return
    np.testing.assert_array_equal(pts, np.asarray(open3d.io.read_point_cloud(str(path)).points))


def test_einops_stand_in_matches_einops(tool):
    einops = pytest.importorskip("einops")
    x = torch.randn(2, 5, 12)
    y = torch.randn(2, 5, 7, 12)
    for t, pattern in ((x, "b n (h c) -> b h n c"), (y, "b n m (h c) -> b h n m c")):
        assert torch.equal(tool._rearrange(t, pattern, h=4), einops.rearrange(t, pattern, h=4)), pattern
    z = torch.randn(2, 4, 5, 3)
    assert torch.equal(tool._rearrange(z, "b h n c -> b n (h c)"), einops.rearrange(z, "b h n c -> b n (h c)"))


def test_stand_ins_build_the_official_model(geotransformer_official, tmp_path):
    """With easydict, einops, ipdb, IPython, matplotlib and Open3D unimportable (a fresh process), the official
    3DMatch model builds on the stand-ins, its kernel points read through the PLY stand-in and
    equal to those of a build with the real packages (same seed)."""
    g = geotransformer_official
    want = g.experiment("3dmatch").build_model(seed=0).backbone.encoder1_1.KPConv.kernel_points.detach().numpy()
    np.save(tmp_path / "want.npy", want)
    script = textwrap.dedent(f"""
        import sys, importlib.abc
        BLOCKED = {{"easydict", "einops", "ipdb", "IPython", "open3d", "matplotlib"}}
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError("blocked: " + name)
        sys.meta_path.insert(0, Block())
        import numpy as np
        sys.path.insert(0, {str(g.helper.__file__.rsplit("/", 1)[0])!r})
        import geotransformer_reference as ref
        ref.import_reference({str(g.root)!r}, {str(g.build_dir)!r})
        for name in BLOCKED:
            assert sys.modules[name].__spec__ is None, name  # a stand-in, not the package
        got = ref.Experiment({str(g.root)!r}, "3dmatch").build_model(seed=0)
        got = got.backbone.encoder1_1.KPConv.kernel_points.detach().numpy()
        np.testing.assert_array_equal(got, np.load({str(tmp_path / "want.npy")!r}))
        print("ok")
    """)
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and res.stdout.strip().endswith("ok"), res.stderr[-3000:]


def test_load_reference_collate_is_the_official_preparation(geotransformer_official, shared_data):
    """``load_reference(...).collate`` (the benchmarks' path) gives the official stacked batch: the
    same pyramid as ``precompute`` (the tests' path) on a real fragment pair."""
    g = geotransformer_official
    ref = g.helper.load_reference(g.root, "3dmatch")
    cfg = ref.make_cfg()
    d = shared_data / "3dmatch" / "pairs" / "regtr_redkitchen_0_5"
    a = torch.load(d / "cloud_bin_0.pth", weights_only=False).astype(np.float32)[::4]
    b = torch.load(d / "cloud_bin_5.pth", weights_only=False).astype(np.float32)[::4]
    limits = [38, 36, 36, 38]
    batch = ref.collate(
        [
            dict(
                ref_points=a,
                src_points=b,
                ref_feats=np.ones((len(a), 1), np.float32),
                src_feats=np.ones((len(b), 1), np.float32),
                transform=np.eye(4, dtype=np.float32),
            )
        ],
        cfg,
        limits,
    )
    want = g.precompute(torch.from_numpy(np.concatenate([a, b])), torch.tensor([len(a), len(b)]), cfg, limits)
    for key in ("points", "lengths", "neighbors", "subsampling", "upsampling"):
        assert len(batch[key]) == len(want[key]), key
        for x, y in zip(batch[key], want[key]):
            assert torch.equal(x, y), key
    assert callable(ref.create_model) and callable(ref.OverallLoss) and callable(ref.to_cuda)

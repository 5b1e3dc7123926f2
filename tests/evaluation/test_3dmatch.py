"""The 3DMatch protocol end to end on a real fragment pair (redkitchen 0-5 from ../shared/data),
plain and rotated, with the FPFH baseline: the RMSE / RR in the results equal an independent
computation from the real gt.log / gt.info files."""

import json
import math

import numpy as np
import pytest

from oaaformer.eval import main
from oaaformer.metrics import info_rmse_squared

from ..metrics._helpers import read_blocks

SCENE = "7-scenes-redkitchen"


@pytest.fixture(scope="module")
def tree(shared_data, tmp_path_factory):
    """A 3DMatch test tree (GeoTr layout) holding the one real pair whose fragments are shared."""
    return _build_tree(tmp_path_factory.mktemp("3dm"), shared_data)


def _build_tree(root, shared_data):
    frag = root / "data" / "test" / SCENE
    frag.mkdir(parents=True)
    for k in (0, 5):
        (frag / f"cloud_bin_{k}.pth").symlink_to(
            shared_data / "3dmatch/pairs/regtr_redkitchen_0_5" / f"cloud_bin_{k}.pth"
        )
    bench = root / "metadata" / "benchmarks" / "3DMatch" / SCENE
    bench.mkdir(parents=True)
    src = shared_data / "3dmatch/benchmarks/3DMatch" / SCENE
    for name, rows in (("gt.log", 4), ("gt.info", 6)):
        lines = [ln for ln in (src / name).read_text().splitlines() if ln.strip()]
        for k in range(0, len(lines), rows + 1):
            if lines[k].split()[:2] == ["0", "5"]:
                (bench / name).write_text("\n".join(lines[k : k + rows + 1]) + "\n")
    (bench / "gt_overlap.log").write_text((src / "gt_overlap.log").read_text())
    T_gt = read_blocks(src / "gt.log", 4)[(0, 5)]
    info = read_blocks(src / "gt.info", 6)[(0, 5)]
    return root, T_gt, info


@pytest.mark.open3d
@pytest.mark.parametrize("rotated", [False, True])
def test_3dmatch_protocol_on_a_real_pair(tree, tmp_path, capsys, rotated):
    root, T_gt, info = tree
    out = tmp_path / "r.json"
    # FPFH at 5 cm: faster, still a real pair
    argv = _fpfh_argv(root, out, *(["--rotated"] if rotated else []))
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "3DMatch" + ("-rot" if rotated else "") in text and "RR (%)" in text
    res = json.loads(out.read_text())
    (row,) = res["pairs"]
    assert row["scene"] == SCENE and row["key3"] == [SCENE, 0, 5]
    T_est = np.array(row["transform_est"])
    (entry,) = (out.parent / ".eval_cache").glob("*/pairs/*.npz")
    z = np.load(entry)
    if rotated:
        AQ, AP = np.eye(4), np.eye(4)
        AQ[:3, :3], AP[:3, :3] = z["rotation_ref"], z["rotation_src"]
        np.testing.assert_allclose(z["transform_gt"], AQ @ T_gt @ AP.T, atol=1e-9)
        T_plain = np.linalg.inv(AQ) @ T_est @ AP
    else:
        np.testing.assert_allclose(z["transform_gt"], T_gt, atol=1e-12)
        T_plain = T_est
    e2 = info_rmse_squared(T_plain, T_gt, info)
    assert row["rmse"] == pytest.approx(math.sqrt(e2), rel=1e-9)
    assert row["rr"] == float(e2 < 0.04)
    assert res["summary"]["rr"] == row["rr"] and res["summary"]["num_rr_pairs"] == 1
    assert res["summary"]["per_scene"][SCENE]["rr"] == row["rr"]
    assert res["summary"]["fmr"] == float(row["ir"] >= 0.05)


@pytest.mark.open3d
def test_a_benchmark_file_fixed_in_place_is_read_again(shared_data, tmp_path):
    """The cache holds each pair's ground truth; replacing gt.info in place (the remedy for
    a bad entry), even with the same size and mtime, must not leave the old Σ in use."""
    import os
    import re

    root, T_gt, info = _build_tree(tmp_path / "3dm", shared_data)
    argv = [
        "--benchmark",
        "3dmatch",
        "--data-root",
        str(root),
        "--method",
        "fpfh",
        "--estimator",
        "fsr",
        "--device",
        "cpu",
        "--no-progress",
        "--out",
        str(tmp_path / "r.json"),
        "--set",
        "backbone.init_voxel_size=0.05",
    ]
    assert main(argv) == 0
    first = json.loads((tmp_path / "r.json").read_text())["pairs"][0]
    assert math.isfinite(first["rmse"])
    gt_info = root / "metadata" / "benchmarks" / "3DMatch" / SCENE / "gt.info"
    st = gt_info.stat()
    lines = gt_info.read_text().splitlines()
    zeroed = [lines[0]] + [re.sub(r"[1-9]", "0", ln) for ln in lines[1:]]  # same size
    gt_info.write_text("\n".join(zeroed) + "\n")  # the all-zero entry of the Predator copy
    os.utime(gt_info, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert gt_info.stat().st_size == st.st_size
    with pytest.warns(UserWarning, match="Sigma_00 = 0"):
        assert main(argv) == 0
    second = json.loads((tmp_path / "r.json").read_text())["pairs"][0]
    assert second["rmse"] is None and second["rr"] == 0.0  # Σ_00 = 0: a failure, not the cached Σ
    assert len(list((tmp_path / ".eval_cache").glob("*/pairs/*.npz"))) == 2


# ------------------------------------------------------------------ partial roots, layouts, weights


def _listed_among(shared_data, bm, scene, frames):
    """Independent reference: the gt.log pairs of ``scene`` whose two fragments are in ``frames``."""
    return [
        k
        for k in read_blocks(shared_data / "3dmatch/benchmarks" / bm / scene / "gt.log", 4)
        if k[0] in frames and k[1] in frames
    ]


def _predator_root(root, shared_data, frames=(0, 5), benchmarks="benchmarks"):
    """<root>/test/<scene>/cloud_bin_{0,5}.{pth,info.txt} (real fragments) + <root>/<benchmarks>/ (all
    of the real benchmark files, as Predator ships them)."""
    frag = root / "test" / SCENE
    frag.mkdir(parents=True)
    for k in frames:
        for ext in (".pth", ".info.txt"):
            (frag / f"cloud_bin_{k}{ext}").symlink_to(shared_data / "3dmatch/test" / SCENE / f"cloud_bin_{k}{ext}")
    if benchmarks:
        (root / benchmarks).symlink_to(shared_data / "3dmatch/benchmarks", target_is_directory=True)
    return root


def test_a_partial_root_keeps_exactly_the_listed_pairs_among_its_fragments(shared_data, tmp_path):
    from oaaformer.evaluation.benchmarks import build_dataset, get_benchmark

    root = _predator_root(tmp_path / "pred", shared_data, frames=(0, 2, 5, 7))
    for name, bm in (("3dmatch", "3DMatch"), ("3dlomatch", "3DLoMatch")):
        ds = build_dataset(get_benchmark(name), str(root))
        expect = _listed_among(shared_data, bm, SCENE, {0, 2, 5, 7})
        assert [(r["ref_frame"], r["src_frame"]) for r in ds.pairs] == expect and expect
        listed = len(read_blocks(shared_data / "3dmatch/benchmarks" / bm / SCENE / "gt.log", 4))
        assert ds.coverage[SCENE] == (len(expect), listed)
        assert all(kept == 0 for sc, (kept, _) in ds.coverage.items() if sc != SCENE)
        log = read_blocks(shared_data / "3dmatch/benchmarks" / bm / SCENE / "gt.log", 4)
        for k, r in enumerate(ds.pairs):
            np.testing.assert_array_equal(ds.pairs[k]["transform"], log[(r["ref_frame"], r["src_frame"])])


def test_full_shared_root_counts(shared_data):
    """The shared root itself (Predator layout, benchmarks/ beside test/): 1052 / 1136 pairs."""
    from oaaformer.evaluation.benchmarks import build_dataset, get_benchmark

    if len(list((shared_data / "3dmatch/test").iterdir())) != 5:
        pytest.skip("expects the five shared test scenes")
    a = build_dataset(get_benchmark("3dmatch"), str(shared_data / "3dmatch"))
    b = build_dataset(get_benchmark("3dlomatch"), str(shared_data / "3dmatch"), scenes=[SCENE])
    assert len(a) == 1052 and a.coverage[SCENE] == (437, 506)
    assert len(b) == 458 and set(b.coverage) == {SCENE}


def test_geotransformer_variant_gt_info_is_preferred_when_beside(shared_data):
    import warnings

    from oaaformer.data import ThreeDMatch

    home = "sun3d-home_md-home_md_scan9_2012_sep_30"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no Sigma_00 = 0 warning: the fixed copy is read
        ds = ThreeDMatch(shared_data / "3dmatch", split="test", benchmark="3DLoMatch", skip_missing=True, scenes=[home])
    assert "benchmarks_geotransformer_variant" in str(ds.benchmark_files[home]["gt.info"])
    fixed = read_blocks(shared_data / "3dmatch/benchmarks_geotransformer_variant/3DLoMatch" / home / "gt.info", 6)
    k = ds.index_of(home, 23, 25)
    np.testing.assert_array_equal(ds.pairs[k]["info"], fixed[(23, 25)])
    assert ds.pairs[k]["info"][0, 0] > 0


def _fpfh_argv(root, out, *extra):
    return [
        "--benchmark",
        "3dmatch",
        "--data-root",
        str(root),
        "--method",
        "fpfh",
        "--estimator",
        "fsr",
        "--device",
        "cpu",
        "--no-progress",
        "--out",
        str(out),
        "--set",
        "backbone.init_voxel_size=0.05",
        *extra,
    ]


@pytest.mark.open3d
def test_eval_on_a_partial_predator_root_prints_the_per_scene_count(shared_data, tmp_path, capsys):
    root = _predator_root(tmp_path / "pred", shared_data)
    out = tmp_path / "r.json"
    assert main(_fpfh_argv(root, out)) == 0
    text = capsys.readouterr().out
    assert f"{SCENE}: 1 of 506 pairs" in text and "total: 1 of 1623 pairs" in text
    res = json.loads(out.read_text())
    assert [r["key3"] for r in res["pairs"]] == [[SCENE, 0, 5]]
    cov = {c["scene"]: c for c in res["coverage"]}
    assert cov[SCENE] == {"scene": SCENE, "listed": 506, "available": 1, "evaluated": 1}
    # --scenes and --benchmarks-dir (benchmark files elsewhere)
    bare = _predator_root(tmp_path / "bare", shared_data, benchmarks=None)
    assert (
        main(
            _fpfh_argv(
                bare,
                tmp_path / "b.json",
                "--scenes",
                SCENE,
                "--benchmarks-dir",
                str(shared_data / "3dmatch/benchmarks"),
            )
        )
        == 0
    )
    res = json.loads((tmp_path / "b.json").read_text())
    assert [c["scene"] for c in res["coverage"]] == [SCENE] and res["summary"]["num_pairs"] == 1


@pytest.mark.open3d
def test_data_dir_and_metadata_dir_overrides_take_effect(shared_data, tmp_path, capsys):
    """--set data.data_dir / data.metadata_dir (GeoTransformer-style folders elsewhere than the root)."""
    frags = tmp_path / "elsewhere/frags"
    _predator_root(frags, shared_data, benchmarks=None)  # frags/test/<scene>/...
    meta = tmp_path / "elsewhere/meta"
    meta.mkdir()
    (meta / "benchmarks").symlink_to(shared_data / "3dmatch/benchmarks", target_is_directory=True)
    root = tmp_path / "root"
    (root / "data").mkdir(parents=True)  # an empty GeoTransformer root
    argv = _fpfh_argv(
        root, tmp_path / "r.json", "--set", f"data.data_dir={frags}", "--set", f"data.metadata_dir={meta}"
    )
    assert main(argv) == 0
    assert f"{SCENE}: 1 of 506 pairs" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["--scenes", "no-such-scene"], "scenes ['no-such-scene'] are not scenes of 3DMatch"),
        (["--benchmarks-dir", "/nonexistent/bench"], "--benchmarks-dir '/nonexistent/bench' does not exist"),
    ],
)
@pytest.mark.open3d
def test_eval_errors_name_the_fix(shared_data, tmp_path, capsys, argv, expected):
    root = _predator_root(tmp_path / "pred", shared_data)
    assert main(_fpfh_argv(root, tmp_path / "r.json", *argv)) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and expected in err


@pytest.mark.open3d
def test_a_root_without_any_benchmark_fragment_says_where_to_look(shared_data, tmp_path, capsys):
    root = _predator_root(tmp_path / "pred", shared_data, frames=(0,))
    assert main(_fpfh_argv(root, tmp_path / "r.json")) == 2
    err = capsys.readouterr().err
    assert "no 3DMatch pair has both fragments under" in err and "--data-root" in err


def test_weights_names_and_defaults_for_3dmatch(tmp_path, monkeypatch):
    import oaaformer.pretrained as pretrained
    from oaaformer.config import load_config
    from oaaformer.evaluation import weights as evm

    cfg = load_config("3dmatch")
    for name in ("indoor", "scenes"):
        if not (pretrained.WEIGHTS_DIR / f"{name}.pth").is_file():
            pytest.skip(f"bundled {name} weights not installed")
    default = evm.choose_weights(None, cfg, "3dmatch", allow_untrained=False, config_explicit=False)
    assert default.path == pretrained.WEIGHTS_DIR / f"{evm.DEFAULT_BUNDLED['3dmatch']}.pth"
    assert default.source == "bundled"
    assert evm.DEFAULT_BUNDLED["3dmatch"] == "indoor"
    # the checkpoint's network config and its stored inference settings, the benchmark's protocol
    assert default.model_cfg.name == "3dmatch" and default.model_cfg.pose == cfg.pose
    assert default.model_cfg.coarse_matching.tau == pytest.approx(0.03)
    named = evm.choose_weights("indoor", cfg, "3dmatch", allow_untrained=False, config_explicit=False)
    by_path = evm.choose_weights(
        str(pretrained.WEIGHTS_DIR / "indoor.pth"), cfg, "3dmatch", allow_untrained=False, config_explicit=False
    )
    assert named.path == by_path.path == default.path and named.sha256 == by_path.sha256
    # another bundled indoor model by name: its own network config, the same protocol
    scenes = evm.choose_weights("scenes", cfg, "3dmatch", allow_untrained=False, config_explicit=False)
    assert scenes.path == pretrained.WEIGHTS_DIR / "scenes.pth" and scenes.model_cfg.name == "synthetic-scenes"
    assert scenes.model_cfg.pose == cfg.pose
    with pytest.raises(evm.EvalError, match=r"'outdoor' is neither a file nor a bundled name.*bundled: .*indoor"):
        evm.choose_weights("outdoor", cfg, "3dmatch", allow_untrained=False, config_explicit=False)
    # a name resolves to <weights dir>/<name>.pth once that file exists
    wdir = tmp_path / "weights"
    wdir.mkdir()
    (wdir / "outdoor.pth").symlink_to(pretrained.WEIGHTS_DIR / "scenes.pth")
    monkeypatch.setattr(pretrained, "WEIGHTS_DIR", wdir)
    assert (
        evm.choose_weights("outdoor", cfg, "3dmatch", allow_untrained=False, config_explicit=False).path
        == wdir / "outdoor.pth"
    )

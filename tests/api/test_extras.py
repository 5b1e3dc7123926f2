"""The optional dependencies (extras): the core install registers, evaluates and reads every point
format with Open3D, matplotlib and TensorBoard unimportable; a feature whose extra is missing
stops before any work with one line naming the extra that installs it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from oaaformer.errors import EXTRAS, MissingExtraError, require_extra

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def without(monkeypatch):
    """``without("open3d", ...)``: those modules fail to import for the test (as if not installed)."""

    def block(*modules):
        for m in modules:
            monkeypatch.setitem(sys.modules, m, None)

    return block


@pytest.mark.parametrize("module", sorted(EXTRAS))
def test_a_missing_module_names_its_extra(without, module):
    without(module)
    title, extra, _ = EXTRAS[module]
    with pytest.raises(
        MissingExtraError,
        match=rf"^the thing needs {title}, which is not installed: "
        rf'pip install "oaaformer\[{extra}\]"$',
    ):
        require_extra(module, "the thing")
    assert issubclass(MissingExtraError, ImportError)


def test_an_installed_module_that_does_not_import_says_why(tmp_path, monkeypatch):
    for name, error in (
        ("open3d", "libusb-1.0.so.0: cannot open shared object file: No such file or directory"),
        ("matplotlib", "numpy.core.multiarray failed to import"),
    ):
        (tmp_path / name).mkdir()
        (tmp_path / name / "__init__.py").write_text(f"raise ImportError({error!r})\n")
        monkeypatch.delitem(sys.modules, name, raising=False)
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(
        MissingExtraError,
        match=r"FPFH needs Open3D, which is installed but does not import "
        r"\(libusb-1.0.so.0: cannot open.*\); its wheel needs the system "
        r"library libusb-1.0 \(Debian/Ubuntu: apt-get install libusb-1.0-0\)",
    ):
        require_extra("open3d", "FPFH")
    with pytest.raises(
        MissingExtraError,
        match=r"--viz needs matplotlib, which is installed but does not import "
        r"\(numpy.core.multiarray failed to import\); reinstall it: "
        r'pip install "oaaformer\[viz\]"',
    ):
        require_extra("matplotlib", "--viz")


def test_open3d_features_name_the_extra(without, rng):
    from oaaformer.data.kitti import icp_refine
    from oaaformer.registration import estimate_transform, fpfh_correspondences, fpfh_features, ransac

    without("open3d")
    pts = rng.normal(size=(50, 3))
    hint = r'which is not installed: pip install "oaaformer\[open3d\]"'
    for call, what in (
        (lambda: fpfh_features(pts, 0.1), "fpfh_features"),
        (lambda: fpfh_correspondences(pts, pts, 0.1), "fpfh_features"),
        (lambda: ransac(pts, pts, 0.05), "the RANSAC estimator"),
        (lambda: ransac(pts[:2], pts[:2], 0.05), "the RANSAC estimator"),  # whatever the input
        (lambda: estimate_transform("ransac", pts, pts), "the RANSAC estimator"),
        (lambda: icp_refine(pts, pts, np.eye(4)), "the KITTI ICP ground-truth cache"),
    ):
        with pytest.raises(MissingExtraError, match=rf"^{what}.* needs Open3D, {hint}"):
            call()


def test_figures_name_the_extra(without, rng):
    from oaaformer.viz import render_registration

    without("matplotlib")
    pts = rng.normal(size=(50, 3))
    with pytest.raises(
        MissingExtraError,
        match=r"needs matplotlib, which is not installed: "
        r'pip install "oaaformer\[viz\]"',
    ):
        render_registration("/nonexistent/fig.png", pts, pts, np.eye(4))


def test_register_with_ransac_stops_before_the_model_loads(without, rng, monkeypatch):
    import oaaformer
    import oaaformer.api as api

    without("open3d")
    monkeypatch.setattr(api, "load_model", lambda *a, **k: pytest.fail("the model loaded"))
    pts = rng.normal(size=(100, 3))
    with pytest.raises(MissingExtraError, match=r"register\(estimator='ransac'\) needs Open3D.*oaaformer\[open3d\]"):
        oaaformer.register(pts, pts + 0.1, estimator="ransac")


@pytest.mark.parametrize(
    "argv, blocked, message",
    [
        (
            ["register", "missing_src.ply", "missing_ref.ply", "--estimator", "ransac"],
            "open3d",
            "oaaformer register --estimator ransac needs Open3D, which is not installed: "
            'pip install "oaaformer[open3d]"',
        ),
        (
            ["register", "missing_src.ply", "missing_ref.ply", "--viz", "{tmp}/fig.png"],
            "matplotlib",
            'oaaformer register --viz needs matplotlib, which is not installed: pip install "oaaformer[viz]"',
        ),
        (["demo", "--viz", "{tmp}/demo.png"], "matplotlib", "oaaformer demo --viz needs matplotlib"),
        (["demo", "--estimator", "ransac"], "open3d", "oaaformer demo --estimator ransac needs Open3D"),
        (["bench", "--estimator", "ransac"], "open3d", "oaaformer bench --estimator ransac needs Open3D"),
    ],
)
def test_the_commands_stop_before_any_work(without, capfd, tmp_path, argv, blocked, message):
    """The input files do not even exist: the missing extra is reported first, in one line."""
    from oaaformer.cli import main

    without(blocked)
    assert main([a.format(tmp=tmp_path) for a in argv]) == 2
    out, err = capfd.readouterr()
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err, err
    assert not (tmp_path / "fig.png").exists() and not (tmp_path / "demo.png").exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--method", "fpfh"], '--method fpfh needs Open3D, which is not installed: pip install "oaaformer[open3d]"'),
        (["--estimator", "ransac"], "--estimator ransac needs Open3D, which is not installed"),
    ],
)
def test_eval_stops_before_any_work(without, capsys, argv, message):
    from oaaformer.eval import main

    without("open3d")
    assert (
        main(
            [
                "--benchmark",
                "synthetic",
                "--config",
                "tiny",
                "--max-pairs",
                "1",
                "--device",
                "cpu",
                "--no-progress",
                "--no-cache",
                *argv,
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err


def test_info_names_the_extras(without, capsys):
    from oaaformer.cli import main

    without("open3d", "matplotlib")
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    assert 'open3d     not installed (FPFH, RANSAC, KITTI ICP cache: pip install "oaaformer[open3d]")' in out
    assert 'matplotlib not installed (--viz figures: pip install "oaaformer[viz]")' in out


def test_the_core_commands_run_without_the_extras(tmp_path):
    """A fresh process in which Open3D, matplotlib and TensorBoard cannot be imported: reading PLY
    and PCD, `oaaformer register`, `oaaformer demo` and `oaaformer eval` on the learned model all
    work, and none of the three was imported."""
    from oaaformer.api import demo_pair

    pair = demo_pair(0)
    src, ref = pair["src_points"], pair["ref_points"]
    # the source as binary PLY (the package's writer), the reference as ASCII PCD (written here)
    from oaaformer.io import write_points

    write_points(tmp_path / "src.ply", src)
    head = (
        f"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {len(ref)}\nHEIGHT 1\n"
        f"POINTS {len(ref)}\nDATA ascii\n"
    )
    (tmp_path / "ref.pcd").write_text(
        head + "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in ref.astype(np.float32).astype(np.float64).tolist())
    )
    script = textwrap.dedent(f"""
        import importlib.abc, json, sys
        BLOCKED = {{"open3d", "matplotlib", "tensorboard"}}
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ModuleNotFoundError("blocked: " + name, name=name)
        sys.meta_path.insert(0, Block())
        from oaaformer.cli import main
        from oaaformer.io import read_points
        tmp = {str(tmp_path)!r}
        assert read_points(tmp + "/src.ply").shape == ({len(src)}, 3)
        assert read_points(tmp + "/ref.pcd").shape == ({len(ref)}, 3)
        codes = [main(["register", tmp + "/src.ply", tmp + "/ref.pcd", "--weights", "untrained", "--device", "cpu",
                       "--out", tmp + "/T.txt", "--save-aligned", tmp + "/aligned.ply", "--json"]),
                 main(["demo", "--device", "cpu", "--json"]),
                 main(["eval", "--benchmark", "synthetic", "--config", "tiny", "--max-pairs", "1", "--device", "cpu",
                       "--no-progress", "--no-cache", "--out", tmp + "/eval.json"])]
        imported = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
        print("RESULT", json.dumps({{"codes": codes, "imported": imported}}))
    """)
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    env.pop("OAAFORMER_DEBUG", None)
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=600, cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.rsplit("RESULT", 1)[1])
    assert result == {"codes": [0, 0, 0], "imported": []}, proc.stderr[-3000:]
    T = np.loadtxt(tmp_path / "T.txt")
    assert T.shape == (4, 4) and np.isfinite(T).all()
    assert json.loads((tmp_path / "eval.json").read_text())["summary"]["num_pairs"] == 1


def test_the_package_metadata_keeps_the_extras_out_of_the_core():
    tomllib = pytest.importorskip("tomllib", reason="tomllib is in the standard library from Python 3.11")
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = {d.split(">")[0].split("=")[0].split("[")[0].strip() for d in meta["dependencies"]}
    assert core == {"numpy", "torch", "scipy", "h5py", "pyyaml", "tqdm"}
    extras = meta["optional-dependencies"]
    assert extras["open3d"] == ["open3d>=0.17"] and extras["viz"] == ["matplotlib>=3.5"]
    assert extras["train"] == ["tensorboard>=2.10"] and extras["all"] == ["oaaformer[open3d,viz,train]"]
    for module, (_, extra, _) in EXTRAS.items():
        assert any(d.startswith(module) for d in extras[extra]), (module, extra)
    # CI installs every extra, so the tests of those features run there
    assert '".[dev,docs,open3d,viz,train]"' in (ROOT / "tools/test.sh").read_text()

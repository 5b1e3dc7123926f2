"""The ``oaaformer`` console script: info, argument handling, one-line errors for bad input (exit
code 2, no traceback), outputs that are never overwritten without --force, and real runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from oaaformer.cli import main
from oaaformer.io import read_points


def run_cli(capfd, *argv):
    """Run ``main`` in-process; return (exit code, stdout, stderr) captured at the fd level (so
    output printed by C libraries such as Open3D's PLY reader is seen too)."""
    code = main([str(a) for a in argv])
    out, err = capfd.readouterr()
    return code, out, err


def assert_one_line_error(code, err, *needles):
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got {len(lines)}:\n{err}"
    assert "Traceback" not in err
    assert lines[0].startswith("error: ") or lines[0].startswith("oaaformer")
    for needle in needles:
        assert needle in lines[0], lines[0]


@pytest.fixture
def clouds(tmp_path, rng):
    """Two distinct small object-scale clouds (unit-sphere scale, like the tiny config)."""
    a = rng.normal(size=(400, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = a @ np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]).T + 0.1
    np.save(tmp_path / "src.npy", a)
    np.save(tmp_path / "ref.npy", b)
    return tmp_path / "src.npy", tmp_path / "ref.npy"


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    """A self-describing checkpoint of the tiny config (initial weights, step 0)."""
    from oaaformer.config import load_config
    from oaaformer.io import save_checkpoint
    from oaaformer.models import build_model

    cfg = load_config("tiny")
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("w") / "tiny.pth", build_model(cfg), cfg, step=0)


# ------------------------------------------------------------------------------------- info/help


def test_info(capfd):
    code, out, err = run_cli(capfd, "info")
    import oaaformer

    assert code == 0 and err == ""
    assert f"oaaformer {oaaformer.__version__}" in out
    assert f"torch      {torch.__version__}" in out
    for word in (
        "build      Release" if "Release" in out else "build",
        "OpenMP",
        "threads",
        "cuda",
        "open3d",
        "weights",
        "presets",
    ):
        assert word in out


def test_help_and_no_command(capfd):
    with pytest.raises(SystemExit) as info:
        main(["register", "--help"])
    assert info.value.code == 0
    out, _ = capfd.readouterr()
    for flag in (
        "--weights",
        "--estimator",
        "--voxel-size",
        "--device",
        "--out",
        "--save-aligned",
        "--viz",
        "--json",
        "--force",
        "{fsr,lgr,svd,ransac}",
    ):
        assert flag in out
    code, out, _ = run_cli(capfd)
    assert code == 2 and "register" in out and "demo" in out and "info" in out


# ---------------------------------------------------------------------------------- bad input


def test_missing_file(capfd, clouds, tmp_path):
    src, _ = clouds
    code, _, err = run_cli(capfd, "register", src, tmp_path / "nope.ply")
    assert_one_line_error(code, err, "nope.ply", "does not exist")


@pytest.mark.parametrize("ext", [".ply", ".npy", ".bin"])
def test_empty_file(capfd, clouds, tmp_path, ext):
    src, _ = clouds
    (tmp_path / f"empty{ext}").write_bytes(b"")
    code, _, err = run_cli(capfd, "register", src, tmp_path / f"empty{ext}")
    assert_one_line_error(code, err, f"empty{ext}", "empty")


def test_unsupported_extension(capfd, clouds, tmp_path):
    src, _ = clouds
    (tmp_path / "mesh.obj").write_text("v 0 0 0\n")
    code, _, err = run_cli(capfd, "register", src, tmp_path / "mesh.obj")
    assert_one_line_error(code, err, "unsupported file extension '.obj'")


def test_wrong_column_count(capfd, clouds, tmp_path):
    src, _ = clouds
    np.savetxt(tmp_path / "two.xyz", np.ones((10, 2)))
    code, _, err = run_cli(capfd, "register", src, tmp_path / "two.xyz")
    assert_one_line_error(code, err, "two.xyz", "2 column(s), expected at least 3")


def test_nan(capfd, clouds, tmp_path):
    src, _ = clouds
    bad = np.load(src)
    bad[3] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    code, _, err = run_cli(capfd, "register", tmp_path / "nan.npy", src)
    assert_one_line_error(code, err, "nan.npy", "NaN/Inf")


def test_corrupt_ply_prints_nothing_else(capfd, clouds, tmp_path):
    # Open3D's C parser prints to the process stderr on a broken file; the user sees one line
    src, _ = clouds
    (tmp_path / "cut.ply").write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 9\nproperty float x\n"
        b"property float y\nproperty float z\nend_header\n1 2 3\n"
    )
    code, _, err = run_cli(capfd, "register", src, tmp_path / "cut.ply")
    assert_one_line_error(code, err, "cut.ply", "truncated or corrupt")


def test_identical_clouds(capfd, clouds, tmp_path):
    src, _ = clouds
    code, _, err = run_cli(capfd, "register", src, src)
    assert_one_line_error(code, err, "identical")
    np.savetxt(tmp_path / "copy.xyz", np.load(src), fmt="%.17g")  # same points, other file
    code, _, err = run_cli(capfd, "register", src, tmp_path / "copy.xyz")
    assert_one_line_error(code, err, "identical")


def test_corrupt_and_missing_weights(capfd, clouds, tmp_path, tiny_weights):
    src, ref = clouds
    data = Path(tiny_weights).read_bytes()
    (tmp_path / "cut.pth").write_bytes(data[: len(data) // 3])
    code, _, err = run_cli(capfd, "register", src, ref, "--weights", tmp_path / "cut.pth")
    assert_one_line_error(code, err, "cut.pth", "corrupt or truncated")
    (tmp_path / "text.pth").write_text("definitely not a checkpoint")
    code, _, err = run_cli(capfd, "register", src, ref, "--weights", tmp_path / "text.pth")
    assert_one_line_error(code, err, "text.pth", "corrupt or truncated")
    code, _, err = run_cli(capfd, "register", src, ref, "--weights", tmp_path / "none.pth")
    assert_one_line_error(code, err, "none.pth", "does not exist")


def test_bundled_weights_not_available(capfd, clouds, tmp_path, monkeypatch):
    from oaaformer import pretrained

    monkeypatch.setattr(pretrained, "WEIGHTS_DIR", tmp_path)  # an installation without bundled weights
    src, ref = clouds
    code, _, err = run_cli(capfd, "register", src, ref)
    assert_one_line_error(code, err, "bundled weights 'indoor' are not available", "--weights")


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--estimator", "icp"], "invalid choice: 'icp'"),
        (["--voxel-size", "-1"], "--voxel-size must be a positive number"),
        (["--voxel-size", "abc"], "invalid float value"),
        (["--device", "tpu"], "--device must be cpu, cuda or cuda:N, got 'tpu'"),
        (["--out", "T.csv"], "--out 'T.csv' must end in .txt or .npy"),
        (["--save-aligned", "A.xyz"], "--save-aligned 'A.xyz' must end in .ply or .npy"),
        (["--viz", "fig.jpg"], "--viz 'fig.jpg' must end in .png"),
        (["--bogus"], "unrecognized arguments: --bogus"),
    ],
)
def test_bad_arguments(capfd, clouds, argv, needle):
    src, ref = clouds
    code, _, err = run_cli(capfd, "register", src, ref, *argv)
    assert_one_line_error(code, err, needle)


def test_outputs_never_overwritten_without_force(capfd, clouds, tmp_path, tiny_weights):
    src, ref = clouds
    for flag, name in (("--out", "T.txt"), ("--save-aligned", "A.ply"), ("--viz", "F.png")):
        target = tmp_path / name
        target.write_text("keep me")
        code, _, err = run_cli(capfd, "register", src, ref, "--weights", tiny_weights, flag, target)
        assert_one_line_error(code, err, name, "exists", "--force")
        assert target.read_text() == "keep me"


def test_console_script_subprocess(clouds, tmp_path):
    """The installed entry point itself: exit code 2 and one stderr line, no traceback."""
    src, _ = clouds
    (tmp_path / "empty.pcd").write_bytes(b"")
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    env.pop("OAAFORMER_DEBUG", None)
    proc = subprocess.run(
        [sys.executable, "-m", "oaaformer.cli", "register", str(src), str(tmp_path / "empty.pcd")],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
    assert "empty.pcd" in proc.stderr and proc.stdout == ""


# --------------------------------------------------------------------------------- real runs


@pytest.mark.viz
def test_register_writes_outputs(capfd, clouds, tmp_path, tiny_weights):
    src, ref = clouds
    out_t, out_a, out_v = tmp_path / "T.txt", tmp_path / "aligned.ply", tmp_path / "fig.png"
    out_t.write_text("old")
    code, out, err = run_cli(
        capfd,
        "register",
        src,
        ref,
        "--weights",
        tiny_weights,
        "--estimator",
        "svd",
        "--out",
        out_t,
        "--save-aligned",
        out_a,
        "--viz",
        out_v,
        "--force",
    )
    assert code == 0, err
    T = np.loadtxt(out_t)
    assert T.shape == (4, 4) and np.isfinite(T).all()
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    assert "transform (source -> reference):" in out and "status:" in out and "inliers" in out
    printed = np.array([[float(v) for v in line.split()] for line in out.splitlines()[2:6]])
    np.testing.assert_allclose(printed, T, atol=2e-6)
    # the aligned source is the full-resolution source moved by T
    moved = np.load(src) @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(read_points(out_a), moved, atol=1e-5)
    assert out_v.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "UNTRAINED" in out  # a step-0 checkpoint holds initial weights and is labelled so


def test_register_json_and_npy(capfd, clouds, tmp_path, tiny_weights):
    src, ref = clouds
    code, out, err = run_cli(
        capfd,
        "register",
        src,
        ref,
        "--weights",
        tiny_weights,
        "--estimator",
        "svd",
        "--json",
        "--out",
        tmp_path / "T.npy",
    )
    assert code == 0, err
    doc = json.loads(out)
    T = np.load(tmp_path / "T.npy")
    np.testing.assert_allclose(np.array(doc["transform"]), T)
    for key in (
        "num_inliers",
        "inlier_ratio",
        "num_competing_inliers",
        "support_margin",
        "estimated_overlap",
        "confidence",
        "success",
        "timings",
        "predicted_overlap_src",
        "preprocessing",
    ):
        assert key in doc
    assert doc["inputs"] == {"src": str(src), "ref": str(ref)} and doc["trained"] is False
    assert set(doc["timings"]) >= {"load", "preprocess", "network", "pose", "total"}

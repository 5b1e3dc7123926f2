"""Shared fixtures: the real-data root, seeds, device markers and the tools/ script loader."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest

_REPO = Path(__file__).resolve().parent.parent


def find_data_root() -> Path | None:
    """``$OAAFORMER_DATA`` if set, else ``../shared/data`` next to the repository (or its parents)."""
    env = os.environ.get("OAAFORMER_DATA")
    if env:
        return Path(env) if Path(env).is_dir() else None
    for base in [_REPO, *_REPO.parents]:
        cand = base.parent / "shared" / "data"
        if cand.is_dir():
            return cand
        cand = base / "shared" / "data"
        if cand.is_dir():
            return cand
    return None


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Root of the real sample data; skips (with the reason) when it is absent."""
    root = find_data_root()
    if root is None:
        pytest.skip("real sample data not found: set OAAFORMER_DATA or place it at ../shared/data")
    return root


def find_geotransformer_reference() -> Path | None:
    """The official GeoTransformer checkout (a test oracle only): ``$OAAFORMER_GEOTR_REFERENCE``
    if set, else ``../shared/reference/geotransformer`` next to the repository."""
    env = os.environ.get("OAAFORMER_GEOTR_REFERENCE")
    cand = Path(env) if env else _REPO.parent / "shared" / "reference" / "geotransformer"
    return cand if (cand / "geotransformer" / "modules").is_dir() and (cand / "experiments").is_dir() else None


@pytest.fixture(scope="session")
def geotransformer_reference() -> Path:
    """Root of the official GeoTransformer code (qinzheng93/GeoTransformer, unchanged); skips
    (with the reason) when it is absent."""
    root = find_geotransformer_reference()
    if root is None:
        pytest.skip(
            "official GeoTransformer code not found: set OAAFORMER_GEOTR_REFERENCE or place it "
            "at ../shared/reference/geotransformer"
        )
    return root


@pytest.fixture(scope="session")
def geotransformer_official(geotransformer_reference, request, tmp_path_factory):
    """The official GeoTransformer code made importable (tools/geotransformer_reference.py, as
    ``.helper``): its extension compiled once into pytest's cache folder
    (``.pytest_cache/d/geotransformer-ext``; a session tmp folder with the cache plugin off).
    ``.experiment(preset)`` loads an experiment folder; ``.build_dir`` is the build folder."""
    import types

    helper = _import_tool("geotransformer_reference")
    cache = getattr(request.config, "cache", None)
    build = (
        Path(cache.mkdir("geotransformer-ext")) if cache is not None else tmp_path_factory.mktemp("geotransformer-ext")
    )
    helper.import_reference(geotransformer_reference, build)
    experiments = {}

    def experiment(preset):
        if preset not in experiments:
            experiments[preset] = helper.Experiment(geotransformer_reference, preset)
        return experiments[preset]

    return types.SimpleNamespace(
        root=geotransformer_reference,
        experiment=experiment,
        precompute=helper.precompute,
        helper=helper,
        build_dir=build,
    )


def _sigint_default() -> None:
    # A shell without job control starts background jobs with SIGINT ignored, and a child inherits
    # that, so Python would install no KeyboardInterrupt handler: give the child the default back.
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.fixture(scope="session")
def interruptible_popen():
    """``interruptible_popen(cmd, **kw)``: ``subprocess.Popen`` whose child handles SIGINT as a
    terminal's Ctrl-C, however the test run itself was started (e.g. ``nohup ... &``)."""
    import subprocess

    def popen(cmd, **kwargs):
        return subprocess.Popen(cmd, preexec_fn=_sigint_default, **kwargs)

    return popen


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def _import_tool(name: str):
    spec = importlib.util.spec_from_file_location(f"{name}_tool", _REPO / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _z_pose(deg: float, shift) -> np.ndarray:
    T = np.eye(4)
    a = np.deg2rad(deg)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = shift
    return T


@pytest.fixture(scope="session")
def z_pose():
    """``z_pose(deg, shift)``: ``(4, 4) float64`` rotation by ``deg`` about z, then translation ``shift``."""
    return _z_pose


@pytest.fixture(scope="session")
def load_tool():
    """``load_tool(name)`` imports ``tools/<name>.py`` (scripts, not a package) as a module."""
    return _import_tool


def pytest_collection_modifyitems(config, items):
    try:
        import torch

        has_cuda = torch.cuda.is_available()
    except Exception:  # pragma: no cover
        has_cuda = False
    if not has_cuda:
        skip = pytest.mark.skip(reason="needs a CUDA device")
        for item in items:
            if "gpu" in item.keywords:
                item.add_marker(skip)
    # the optional dependencies (extras): tools/test.sh installs them all, so these run in CI
    import importlib.util

    for marker, module, extra in (("open3d", "open3d", "open3d"), ("viz", "matplotlib", "viz")):
        if importlib.util.find_spec(module) is None:
            skip = pytest.mark.skip(reason=f'needs {module}, not installed (pip install "oaaformer[{extra}]")')
            for item in items:
                if item.get_closest_marker(marker) is not None:
                    item.add_marker(skip)

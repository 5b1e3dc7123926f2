"""Load the official GeoTransformer code (a local checkout, unchanged) as a side-by-side peer.

Benchmarks and parity checks run the official model next to ours; this module makes its
experiment folders importable without installing that project:

    ref = load_reference("path/to/GeoTransformer", "3dmatch")
    cfg = ref.make_cfg(); model = ref.create_model(cfg); loss = ref.OverallLoss(cfg)
    batch = ref.collate([data_dict], cfg, neighbor_limits)

Its C++ extension (grid subsampling and radius search, CPU only) is compiled once with
``torch.utils.cpp_extension.load`` into a build folder (default ``~/.cache/oaaformer/geotransformer-ext``).
Packages that its modules import but the model does not use (IPython, ipdb, and Open3D where it is
not installed) are replaced by empty modules; ``easydict`` by a minimal attribute dict if absent.
"""
from __future__ import annotations

import importlib
import os
import sys
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, List, Optional

EXPERIMENTS = {
    "3dmatch": "geotransformer.3dmatch.stage4.gse.k3.max.oacl.stage2.sinkhorn",
    "kitti": "geotransformer.kitti.stage5.gse.k3.max.oacl.stage2.sinkhorn",
    "modelnet": "geotransformer.modelnet.rpmnet.stage4.gse.k3.max.oacl.stage2.sinkhorn",
}
_EXT_SOURCES = [
    "geotransformer/extensions/extra/cloud/cloud.cpp",
    "geotransformer/extensions/cpu/grid_subsampling/grid_subsampling.cpp",
    "geotransformer/extensions/cpu/grid_subsampling/grid_subsampling_cpu.cpp",
    "geotransformer/extensions/cpu/radius_neighbors/radius_neighbors.cpp",
    "geotransformer/extensions/cpu/radius_neighbors/radius_neighbors_cpu.cpp",
    "geotransformer/extensions/pybind.cpp",
]


@dataclass
class Reference:
    """One official experiment: its config factory, model factory, loss class and collate."""
    root: Path
    experiment: str
    make_cfg: Callable[[], Any]
    create_model: Callable[[Any], Any]
    OverallLoss: type
    collate_stack: Callable
    calibrate_neighbors: Callable
    to_cuda: Callable

    def collate(self, data_dicts: List[dict], cfg, neighbor_limits: List[int]) -> dict:
        """The official stacked batch (``[ref_1..ref_B, src_1..src_B]``) of ``data_dicts``
        (each with ``ref_points``, ``src_points`` (N, 3) float32, ``ref_feats``, ``src_feats``
        (N, 1) float32 and ``transform`` (4, 4) float32)."""
        return self.collate_stack(data_dicts, cfg.backbone.num_stages, cfg.backbone.init_voxel_size,
                                  cfg.backbone.init_radius, neighbor_limits, precompute_data=True)


def _stub(name: str) -> None:
    mod = types.ModuleType(name)
    mod.embed = lambda *a, **k: None  # IPython.embed is imported, never called on these paths
    mod.set_trace = lambda *a, **k: None
    sys.modules.setdefault(name, mod)


def _read_binary_ply(path: str):
    """``open3d.io.read_point_cloud`` for a binary little-endian PLY of float x, y, z vertices."""
    import numpy as np
    raw = Path(path).read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    lines = head.decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise ValueError(f"{path}: expected a binary little-endian PLY")
    count = next(int(ln.split()[2]) for ln in lines if ln.startswith("element vertex"))
    types_ = [ln.split()[1] for ln in lines if ln.startswith("property")]
    dtype = {"float64": "<f8", "double": "<f8", "float32": "<f4", "float": "<f4"}[types_[0]]
    pts = np.frombuffer(body, dtype=dtype, count=count * len(types_)).reshape(count, len(types_))[:, :3]
    return types.SimpleNamespace(points=pts.astype(np.float64))


def _install_stubs() -> None:
    for name in ("IPython", "ipdb"):
        try:
            importlib.import_module(name)
        except ImportError:
            _stub(name)
    try:
        importlib.import_module("open3d")
    except ImportError:
        _stub("open3d")
        # the official KPConv reads its kernel disposition (a small binary PLY) through Open3D
        sys.modules["open3d"].io = types.SimpleNamespace(read_point_cloud=_read_binary_ply)
    try:
        importlib.import_module("easydict")
    except ImportError:
        mod = types.ModuleType("easydict")

        class EasyDict(dict):
            def __getattr__(self, key):
                try:
                    return self[key]
                except KeyError:
                    raise AttributeError(key) from None

            def __setattr__(self, key, value):
                self[key] = value

        mod.EasyDict = EasyDict
        sys.modules["easydict"] = mod


def build_extension(root: Path, build_dir: Optional[Path] = None, verbose: bool = False):
    """Compile (once) and register the official ``geotransformer.ext`` module."""
    if "geotransformer.ext" in sys.modules:
        return sys.modules["geotransformer.ext"]
    from torch.utils.cpp_extension import load
    build_dir = Path(build_dir or os.environ.get("OAAFORMER_GEOTR_BUILD",
                                                 Path.home() / ".cache" / "oaaformer" / "geotransformer-ext"))
    build_dir.mkdir(parents=True, exist_ok=True)
    # its sources include ATen/cuda/CUDAContext.h but use no CUDA: an empty header of that name,
    # first on the include path, lets them compile against a CPU-only torch
    shim = build_dir / "cpu_shim" / "ATen" / "cuda"
    shim.mkdir(parents=True, exist_ok=True)
    (shim / "CUDAContext.h").write_text("#pragma once\n")
    ext = load(name="geotransformer_ext", sources=[str(root / s) for s in _EXT_SOURCES],
               build_directory=str(build_dir), extra_cflags=["-O3", f"-I{build_dir / 'cpu_shim'}"],
               verbose=verbose)
    sys.modules["geotransformer.ext"] = ext
    return ext


def load_reference(root, benchmark: str = "3dmatch", build_dir: Optional[Path] = None) -> Reference:
    """Import the official experiment ``benchmark`` (3dmatch | kitti | modelnet) from ``root``."""
    root = Path(root).resolve()
    if not (root / "geotransformer").is_dir():
        raise FileNotFoundError(f"load_reference: root expected a GeoTransformer checkout (with a "
                                f"geotransformer/ package), got {root}")
    if benchmark not in EXPERIMENTS:
        raise ValueError(f"load_reference: benchmark expected one of {sorted(EXPERIMENTS)}, got {benchmark!r}")
    _install_stubs()
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    build_extension(root, build_dir)
    exp_dir = root / "experiments" / EXPERIMENTS[benchmark]
    # its config creates output folders inside the checkout on import: keep the checkout untouched
    common = importlib.import_module("geotransformer.utils.common")
    common.ensure_dir = lambda path: None
    # each experiment has top-level modules named config/backbone/model/loss: import them fresh
    for name in ("config", "backbone", "model", "loss"):
        sys.modules.pop(name, None)
    sys.path.insert(0, str(exp_dir))
    try:
        config = importlib.import_module("config")
        model = importlib.import_module("model")
        loss = importlib.import_module("loss")
    finally:
        sys.path.remove(str(exp_dir))
    data = importlib.import_module("geotransformer.utils.data")
    torch_utils = importlib.import_module("geotransformer.utils.torch")
    return Reference(root, EXPERIMENTS[benchmark], config.make_cfg, model.create_model, loss.OverallLoss,
                     data.registration_collate_fn_stack_mode, data.calibrate_neighbors_stack_mode,
                     torch_utils.to_cuda)

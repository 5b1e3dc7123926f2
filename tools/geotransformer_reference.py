"""The official GeoTransformer code (qinzheng93/GeoTransformer, MIT), imported from a local checkout
as it is: the test oracle (tests/conftest.py's ``geotransformer_official`` fixture) and the peer of
the benchmarks that run it next to ours (bench_train, bench_geotransformer_parity,
bench_register). Nothing of it is copied into the library.

    ref = load_reference("path/to/GeoTransformer", "3dmatch")       # benchmarks
    cfg = ref.make_cfg(); model = ref.create_model(cfg); loss = ref.OverallLoss(cfg)
    batch = ref.collate([data_dict], cfg, neighbor_limits)

    import_reference(root, build_dir); exp = Experiment(root, "3dmatch")   # tests
    model = exp.build_model(seed=0); data = precompute(points, lengths, exp.cfg, limits)
    with cpu_only(): out = model(data)

Its C++ extension (``geotransformer.ext``: grid subsampling and radius neighbours, CPU sources
only) is compiled with ``torch.utils.cpp_extension.load`` into a build folder (default
``$OAAFORMER_GEOTR_BUILD``, else ``~/.cache/oaaformer/geotransformer-ext``) as one translation
unit. Its experiment folders (``config.py``, ``backbone.py``, ``model.py``, ``loss.py``) are
loaded under unique module names.

Stand-ins replace packages that the reference imports but the project does not depend on, only
where they cannot be imported: ``easydict`` (attribute dict), ``einops.rearrange`` (the patterns
of its attention layers), ``ipdb`` and ``IPython.embed`` (unused imports), ``matplotlib.pyplot``
(imported by its kernel-point module for plots it never draws here) and ``open3d``, whose
``io.read_point_cloud`` reads the kernel-disposition PLY of its KPConv (GPU machines often have
no Open3D; both are optional extras of oaaformer). ``ensure_dir`` is replaced while a
``config.py`` runs (it would create output folders inside the checkout).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import re
import sys
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

EXPERIMENTS = {
    "3dmatch": "geotransformer.3dmatch.stage4.gse.k3.max.oacl.stage2.sinkhorn",
    "kitti": "geotransformer.kitti.stage5.gse.k3.max.oacl.stage2.sinkhorn",
    "modelnet": "geotransformer.modelnet.rpmnet.stage4.gse.k3.max.oacl.stage2.sinkhorn",
}

# relative to geotransformer/extensions: the sources of its setup.py, less the CUDA ones
_EXT_SOURCES = (
    "extra/cloud/cloud.cpp",
    "cpu/grid_subsampling/grid_subsampling.cpp",
    "cpu/grid_subsampling/grid_subsampling_cpu.cpp",
    "cpu/radius_neighbors/radius_neighbors.cpp",
    "cpu/radius_neighbors/radius_neighbors_cpu.cpp",
    "pybind.cpp",
)


def default_build_dir() -> Path:
    """``$OAAFORMER_GEOTR_BUILD`` if set, else ``~/.cache/oaaformer/geotransformer-ext``."""
    env = os.environ.get("OAAFORMER_GEOTR_BUILD")
    return Path(env) if env else Path.home() / ".cache" / "oaaformer" / "geotransformer-ext"


# ------------------------------------------------------------------------------------ stand-ins


class _EasyDict(dict):
    def __getattr__(self, name):
        try:
            return self[name]
        except KeyError:
            raise AttributeError(name) from None

    def __setattr__(self, name, value):
        self[name] = value


def _rearrange(x: torch.Tensor, pattern: str, **sizes) -> torch.Tensor:
    """The reference's patterns only: ``'... (h c) -> b h ... c'`` and ``'b h n c -> b n (h c)'``."""
    lhs, rhs = [s.strip() for s in pattern.split("->")]
    if lhs.endswith("(h c)"):  # split the last axis into heads and move them to axis 0 or 1
        h = sizes["h"]
        y = x.reshape(*x.shape[:-1], h, x.shape[-1] // h)
        lead = len(lhs.split()) - 2  # axes before "(h c)"
        order = re.sub(r"\s+", " ", rhs).split(" ")
        head_at = order.index("h")
        perm = list(range(lead))
        perm.insert(head_at, lead)
        return y.permute(*perm, lead + 1)
    if pattern.replace(" ", "") == "bhnc->bn(hc)":
        b, h, n, c = x.shape
        return x.permute(0, 2, 1, 3).reshape(b, n, h * c)
    raise NotImplementedError(f"einops stand-in: pattern {pattern!r}")


def read_binary_ply(path) -> types.SimpleNamespace:
    """``open3d.io.read_point_cloud`` for a binary little-endian PLY whose vertices start with
    x, y, z (float or double): ``.points`` ``(N, 3) float64``. Enough for the kernel dispositions
    the official KPConv reads (``geotransformer/modules/kpconv/dispositions/*.ply``)."""
    raw = Path(path).read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    lines = head.decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise ValueError(f"{path}: expected a binary little-endian PLY")
    count = next(int(ln.split()[2]) for ln in lines if ln.startswith("element vertex"))
    kinds = [ln.split()[1] for ln in lines if ln.startswith("property")]
    dtype = {"float64": "<f8", "double": "<f8", "float32": "<f4", "float": "<f4"}[kinds[0]]
    if any(k != kinds[0] for k in kinds):
        raise ValueError(f"{path}: expected vertex properties of one type, got {kinds}")
    pts = np.frombuffer(body, dtype=dtype, count=count * len(kinds)).reshape(count, len(kinds))[:, :3]
    return types.SimpleNamespace(points=pts.astype(np.float64))


def _importable(name: str) -> bool:
    # an import, not a spec lookup: an installed package can still fail to load (Open3D without
    # libGL on a headless machine); the reference imports each of these anyway
    try:
        importlib.import_module(name)
        return True
    except Exception:  # ImportError, OSError from a native library, ...
        return False


def install_shims() -> None:
    """Put the stand-ins in ``sys.modules`` for the packages that cannot be imported."""
    if not _importable("easydict"):
        mod = types.ModuleType("easydict")
        mod.EasyDict = _EasyDict
        sys.modules["easydict"] = mod
    if not _importable("einops"):
        mod = types.ModuleType("einops")
        mod.rearrange = _rearrange
        sys.modules["einops"] = mod
    if not _importable("ipdb"):
        mod = types.ModuleType("ipdb")
        mod.set_trace = lambda *a, **k: None
        sys.modules["ipdb"] = mod
    if not _importable("IPython"):
        mod = types.ModuleType("IPython")
        mod.embed = lambda *a, **k: None
        sys.modules["IPython"] = mod
    if not _importable("open3d"):
        # the official KPConv reads its kernel disposition (a small binary PLY) through Open3D;
        # writing a missing one (other kernel sizes) is not stood in for
        mod = types.ModuleType("open3d")
        mod.io = types.SimpleNamespace(read_point_cloud=read_binary_ply)
        sys.modules["open3d"] = mod
    if not _importable("matplotlib"):
        # imported by kernel_points.py, used only to plot kernels it generates (verbose mode)
        mod, pyplot = types.ModuleType("matplotlib"), types.ModuleType("matplotlib.pyplot")
        mod.pyplot = pyplot
        sys.modules["matplotlib"], sys.modules["matplotlib.pyplot"] = mod, pyplot


# ------------------------------------------------------------------------------ extension, import


def build_extension(reference: Path, build_dir: Path | None = None, verbose: bool = False):
    """Compile the reference's CPU extension (cached in ``build_dir``, default
    :func:`default_build_dir`) and register it as ``geotransformer.ext``. One translation unit
    ``#include``s its six sources (the torch headers are parsed once: ~40 s of CPU instead of
    ~2 min). Its ``torch_helper.h`` includes ``ATen/cuda/CUDAContext.h``, unused by the CPU ops:
    an empty header of that name in the build folder stands in on CPU-only torch."""
    if "geotransformer.ext" in sys.modules:
        return sys.modules["geotransformer.ext"]
    from torch.utils.cpp_extension import load

    build_dir = Path(build_dir) if build_dir is not None else default_build_dir()
    ext_dir = Path(reference) / "geotransformer" / "extensions"
    stub = build_dir / "stub_include" / "ATen" / "cuda"
    stub.mkdir(parents=True, exist_ok=True)
    header = stub / "CUDAContext.h"
    if not header.is_file():  # rewritten, its new mtime would make ninja rebuild everything
        header.write_text("#pragma once\n")
    unity = build_dir / "geotransformer_ext_unity.cpp"
    text = "".join(f'#include "{ext_dir / s}"\n' for s in _EXT_SOURCES)
    if not unity.is_file() or unity.read_text() != text:
        unity.write_text(text)
    out = build_dir / "build"
    out.mkdir(parents=True, exist_ok=True)
    ext = load(
        name="geotransformer_ext_reference",
        sources=[str(unity)],
        extra_include_paths=[str(build_dir / "stub_include"), str(ext_dir)],
        extra_cflags=["-O2"],
        build_directory=str(out),
        verbose=verbose,
    )
    sys.modules["geotransformer.ext"] = ext
    return ext


def _check_root(reference) -> Path:
    root = Path(reference).resolve()
    if not (root / "geotransformer").is_dir() or not (root / "experiments").is_dir():
        raise FileNotFoundError(
            f"geotransformer_reference: expected a GeoTransformer checkout (with "
            f"geotransformer/ and experiments/), got {root}"
        )
    return root


def import_reference(reference: Path, build_dir: Path | None = None):
    """Make ``import geotransformer`` the reference package (stand-ins in place, extension built)."""
    reference = _check_root(reference)
    install_shims()
    build_extension(reference, build_dir)
    if str(reference) not in sys.path:
        sys.path.insert(0, str(reference))
    import geotransformer  # noqa: F401  (the reference package)

    return geotransformer


class cpu_only:
    """While active, ``Tensor.cuda()`` returns the tensor itself: the reference calls ``.cuda()``
    unconditionally in a few places (point_to_node_partition, weighted_procrustes, ...)."""

    def __enter__(self):
        self._saved = torch.Tensor.cuda
        torch.Tensor.cuda = lambda self, *args, **kwargs: self
        return self

    def __exit__(self, *exc):
        torch.Tensor.cuda = self._saved
        return False


# ---------------------------------------------------------------------------------- experiments


def _load_module(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class Experiment:
    """One experiment folder (the reference imported first: :func:`import_reference`): ``cfg``
    (its ``make_cfg()``), ``config_module``, ``model_module``, ``loss_module``."""

    def __init__(self, reference: Path, preset: str):
        import geotransformer.utils.common as common

        if preset not in EXPERIMENTS:
            raise ValueError(f"Experiment: preset expected one of {sorted(EXPERIMENTS)}, got {preset!r}")
        self.folder = Path(reference) / "experiments" / EXPERIMENTS[preset]
        tag = preset.replace("3", "three")
        saved = common.ensure_dir
        common.ensure_dir = lambda path: None  # config.py would create output folders in the checkout
        try:
            self.config_module = _load_module(f"_geotr_{tag}_config", self.folder / "config.py")
        finally:
            common.ensure_dir = saved
        self.cfg = self.config_module.make_cfg()
        backbone = _load_module(f"_geotr_{tag}_backbone", self.folder / "backbone.py")
        previous = sys.modules.get("backbone")
        sys.modules["backbone"] = backbone  # model.py does `from backbone import KPConvFPN`
        try:
            self.model_module = _load_module(f"_geotr_{tag}_model", self.folder / "model.py")
        finally:
            if previous is None:
                sys.modules.pop("backbone", None)
            else:
                sys.modules["backbone"] = previous
        self.loss_module = _load_module(f"_geotr_{tag}_loss", self.folder / "loss.py")
        self.preset = preset

    def build_model(self, seed: int = 0) -> torch.nn.Module:
        """The official model with random weights (torch and numpy seeded: the kernel points get a
        random rotation and noise at construction)."""
        torch.manual_seed(seed)
        np.random.seed(seed)  # noqa: NPY002  (the reference draws from the legacy global generator)
        return self.model_module.create_model(self.cfg)

    def build_loss(self) -> torch.nn.Module:
        return self.loss_module.OverallLoss(self.cfg)


def precompute(points: torch.Tensor, lengths: torch.Tensor, cfg, neighbor_limits):
    """The reference collate's input preparation (``precompute_data_stack_mode``)."""
    from geotransformer.utils.data import precompute_data_stack_mode

    out = precompute_data_stack_mode(
        points.float().contiguous(),
        lengths.long(),
        cfg.backbone.num_stages,
        cfg.backbone.init_voxel_size,
        cfg.backbone.init_radius,
        list(neighbor_limits),
    )
    # its neighbour tables are column slices; its trainer's to_cuda copies make them contiguous
    # (its index_select uses .view): the same copy here
    return {k: [t.contiguous() for t in v] for k, v in out.items()}


class Float32Module(torch.nn.Module):
    """Runs ``module`` on float32 copies of its floating inputs: the reference's
    LocalGlobalRegistration allocates float32 buffers (``convert_to_batch``), so in a float64
    model it runs in float32, as it does in the official float32 model."""

    def __init__(self, module: torch.nn.Module):
        super().__init__()
        self.module = module

    def __getattr__(self, name):
        try:
            return super().__getattr__(name)
        except AttributeError:
            return getattr(self._modules["module"], name)

    def forward(self, *args):
        return self.module(*[a.float() if torch.is_tensor(a) and a.is_floating_point() else a for a in args])


# ------------------------------------------------------------------------- the benchmarks' peer


class Reference:
    """One official experiment as the benchmarks use it: ``make_cfg``, ``create_model``,
    ``OverallLoss``, its stacked collate (``collate_stack``, and :meth:`collate`),
    ``calibrate_neighbors`` and ``to_cuda``; ``experiment`` is the loaded :class:`Experiment`.
    (A plain class: tests load tools/ files without registering them in ``sys.modules``, which
    ``dataclass`` needs.)"""

    def __init__(self, root: Path, experiment: Experiment):
        data = importlib.import_module("geotransformer.utils.data")
        torch_utils = importlib.import_module("geotransformer.utils.torch")
        self.root = root
        self.experiment = experiment
        self.make_cfg: Callable[[], Any] = experiment.config_module.make_cfg
        self.create_model: Callable[[Any], Any] = experiment.model_module.create_model
        self.OverallLoss: type = experiment.loss_module.OverallLoss
        self.collate_stack: Callable = data.registration_collate_fn_stack_mode
        self.calibrate_neighbors: Callable = data.calibrate_neighbors_stack_mode
        self.to_cuda: Callable = torch_utils.to_cuda

    def collate(self, data_dicts: list[dict], cfg, neighbor_limits: list[int]) -> dict:
        """The official stacked batch (``[ref_1..ref_B, src_1..src_B]``) of ``data_dicts``
        (each with ``ref_points``, ``src_points`` (N, 3) float32, ``ref_feats``, ``src_feats``
        (N, 1) float32 and ``transform`` (4, 4) float32)."""
        return self.collate_stack(
            data_dicts,
            cfg.backbone.num_stages,
            cfg.backbone.init_voxel_size,
            cfg.backbone.init_radius,
            neighbor_limits,
            precompute_data=True,
        )


def load_reference(root, benchmark: str = "3dmatch", build_dir: Path | None = None) -> Reference:
    """Import the official experiment ``benchmark`` (3dmatch | kitti | modelnet) from ``root``."""
    if benchmark not in EXPERIMENTS:
        raise ValueError(f"load_reference: benchmark expected one of {sorted(EXPERIMENTS)}, got {benchmark!r}")
    root = _check_root(root)
    import_reference(root, build_dir)
    return Reference(root, Experiment(root, benchmark))

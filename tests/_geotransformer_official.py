"""The official GeoTransformer code (qinzheng93/GeoTransformer, MIT) as a test oracle.

Nothing here is copied into the library: the reference checkout is imported as it is. Its C++
extension (``geotransformer.ext``: grid subsampling and radius neighbours) is compiled from its
CPU sources with ``torch.utils.cpp_extension.load`` into a cache folder; its experiment folders
(``config.py``, ``backbone.py``, ``model.py``, ``loss.py``) are loaded under unique module names.

Shims stand in for packages the reference imports but that the project does not depend on,
only when they are not installed: ``easydict`` (attribute dict), ``einops.rearrange`` (the four
patterns of the reference's attention layers), ``ipdb`` and ``IPython.embed`` (unused imports).
``ensure_dir`` is replaced while a ``config.py`` runs (it would create output folders inside the
reference checkout).
"""
from __future__ import annotations

import importlib.util
import re
import sys
import types
from pathlib import Path

import numpy as np
import torch

EXPERIMENTS = {
    "3dmatch": "geotransformer.3dmatch.stage4.gse.k3.max.oacl.stage2.sinkhorn",
    "kitti": "geotransformer.kitti.stage5.gse.k3.max.oacl.stage2.sinkhorn",
    "modelnet": "geotransformer.modelnet.rpmnet.stage4.gse.k3.max.oacl.stage2.sinkhorn",
}

_EXT_SOURCES = ("extra/cloud/cloud.cpp", "cpu/grid_subsampling/grid_subsampling.cpp",
                "cpu/grid_subsampling/grid_subsampling_cpu.cpp", "cpu/radius_neighbors/radius_neighbors.cpp",
                "cpu/radius_neighbors/radius_neighbors_cpu.cpp", "pybind.cpp")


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
    raise NotImplementedError(f"einops shim: pattern {pattern!r}")


def _install_shims() -> None:
    def missing(name):
        try:
            return importlib.util.find_spec(name) is None
        except (ImportError, ValueError):
            return True

    if missing("easydict"):
        mod = types.ModuleType("easydict")
        mod.EasyDict = _EasyDict
        sys.modules["easydict"] = mod
    if missing("einops"):
        mod = types.ModuleType("einops")
        mod.rearrange = _rearrange
        sys.modules["einops"] = mod
    if missing("ipdb"):
        sys.modules["ipdb"] = types.ModuleType("ipdb")
    if missing("IPython"):
        mod = types.ModuleType("IPython")
        mod.embed = lambda *a, **k: None
        sys.modules["IPython"] = mod


def build_extension(reference: Path, build_dir: Path, verbose: bool = False):
    """Compile the reference's CPU extension (cached in ``build_dir``) and register it as
    ``geotransformer.ext``. One translation unit ``#include``s its six sources (the torch headers
    are parsed once: ~40 s of CPU instead of ~2 min). Its ``torch_helper.h`` includes
    ``ATen/cuda/CUDAContext.h``, unused by the CPU ops: an empty header of that name in the build
    folder stands in on CPU-only torch."""
    from torch.utils.cpp_extension import load

    if "geotransformer.ext" in sys.modules:
        return sys.modules["geotransformer.ext"]
    ext_dir = reference / "geotransformer" / "extensions"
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
    ext = load(name="geotransformer_ext_reference", sources=[str(unity)],
               extra_include_paths=[str(build_dir / "stub_include"), str(ext_dir)],
               extra_cflags=["-O2"], build_directory=str(out), verbose=verbose)
    sys.modules["geotransformer.ext"] = ext
    return ext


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


def import_reference(reference: Path, build_dir: Path):
    """Make ``import geotransformer`` the reference package (extension built, shims in place)."""
    _install_shims()
    build_extension(reference, build_dir)
    if str(reference) not in sys.path:
        sys.path.insert(0, str(reference))
    import geotransformer  # noqa: F401  (the reference package)
    return geotransformer


def _load_module(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class Experiment:
    """One experiment folder: ``cfg`` (its ``make_cfg()``), ``model_module``, ``loss_module``."""

    def __init__(self, reference: Path, preset: str):
        import geotransformer.utils.common as common

        folder = reference / "experiments" / EXPERIMENTS[preset]
        tag = preset.replace("3", "three")
        saved = common.ensure_dir
        common.ensure_dir = lambda path: None  # config.py would create output folders in the checkout
        try:
            self.config_module = _load_module(f"_geotr_{tag}_config", folder / "config.py")
        finally:
            common.ensure_dir = saved
        self.cfg = self.config_module.make_cfg()
        backbone = _load_module(f"_geotr_{tag}_backbone", folder / "backbone.py")
        previous = sys.modules.get("backbone")
        sys.modules["backbone"] = backbone  # model.py does `from backbone import KPConvFPN`
        try:
            self.model_module = _load_module(f"_geotr_{tag}_model", folder / "model.py")
        finally:
            if previous is None:
                sys.modules.pop("backbone", None)
            else:
                sys.modules["backbone"] = previous
        self.loss_module = _load_module(f"_geotr_{tag}_loss", folder / "loss.py")
        self.preset = preset

    def build_model(self, seed: int = 0) -> torch.nn.Module:
        """The official model with random weights (torch and numpy seeded: the kernel points get a
        random rotation and noise at construction)."""
        torch.manual_seed(seed)
        np.random.seed(seed)
        return self.model_module.create_model(self.cfg)

    def build_loss(self) -> torch.nn.Module:
        return self.loss_module.OverallLoss(self.cfg)


def precompute(points: torch.Tensor, lengths: torch.Tensor, cfg, neighbor_limits):
    """The reference collate's input preparation (``precompute_data_stack_mode``)."""
    from geotransformer.utils.data import precompute_data_stack_mode

    out = precompute_data_stack_mode(points.float().contiguous(), lengths.long(), cfg.backbone.num_stages,
                                     cfg.backbone.init_voxel_size, cfg.backbone.init_radius, list(neighbor_limits))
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

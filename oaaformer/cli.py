"""The ``oaaformer`` console command.

Subcommands: ``register``, ``demo``, ``info``, ``eval`` (:mod:`oaaformer.eval`), ``train``
(:mod:`oaaformer.train`), ``import-weights``, ``export-weights`` and ``bench``. ``oaaformer eval``
and ``oaaformer train`` take exactly the arguments of ``python -m oaaformer.eval`` and
``python -m oaaformer.train``, which remain as aliases.

Exit codes:
  0    success
  1    an unexpected internal error (with its traceback: a bug to report)
  2    bad input or arguments (one line on stderr, no traceback; set OAAFORMER_DEBUG=1 for
       the traceback); nothing is written
  130  interrupted (Ctrl-C or SIGINT); outputs are written only when complete, so none is partial

Output locations (``--out``, ``--save-aligned``, ``--viz``) are checked before any work, and
warnings are printed as they arise (before the network runs), not after.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

from oaaformer.cli_options import add_device, add_overrides, add_threads, add_weights, check_threads, using_threads
from oaaformer.registration.estimate import ESTIMATORS

TRANSFORM_EXTENSIONS = (".txt", ".npy")
COMMANDS = ("register", "demo", "info", "eval", "train", "import-weights", "export-weights", "bench")
# subcommands whose parser lives in their own module (the python -m form): argv goes there unchanged
DELEGATED = {"eval": "oaaformer.eval", "train": "oaaformer.train"}
EXIT_CODES = """exit codes:
  0    success
  1    internal error (a bug: the traceback is printed)
  2    bad input or arguments (one line on stderr; nothing is written)
  130  interrupted (Ctrl-C / SIGINT)"""


class UsageError(Exception):
    """Bad command line or input: reported as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (the default prints the whole usage block first)."""

    def error(self, message: str):  # noqa: D401 - argparse API
        raise UsageError(f"{self.prog}: {message} (see '{self.prog} --help')")


def _input_error_types() -> tuple:
    from oaaformer.errors import MissingExtraError, RegistrationInputError
    from oaaformer.io import CheckpointError, ExportError, PointCloudError
    from oaaformer.io.outputs import OutputLocationError
    from oaaformer.pretrained import WeightsNotAvailableError

    return (
        UsageError,
        PointCloudError,
        CheckpointError,
        RegistrationInputError,
        WeightsNotAvailableError,
        FileNotFoundError,
        FileExistsError,
        IsADirectoryError,
        PermissionError,
        OutputLocationError,
        ExportError,
        MissingExtraError,
    )


def build_parser() -> argparse.ArgumentParser:
    from oaaformer import __version__
    from oaaformer.pretrained import DEFAULT_WEIGHTS

    p = _Parser(
        prog="oaaformer",
        description="OAAFormer point cloud registration: two scans in, a pose out.",
        epilog=EXIT_CODES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"oaaformer {__version__}")
    sub = p.add_subparsers(dest="command", metavar="{" + ",".join(COMMANDS) + "}", parser_class=_Parser)

    r = sub.add_parser(
        "register",
        help="estimate the rigid transform that maps SRC onto REF",
        description="Estimate the 4x4 rigid transform that maps SRC onto REF "
        "(ref ~= R @ src + t). Reads .ply .pcd .xyz .txt .csv .npy .npz .pth "
        "and KITTI .bin; prints the transform and diagnostics.",
    )
    r.add_argument("src", help="source point cloud file")
    r.add_argument("ref", help="reference (target) point cloud file")
    add_weights(
        r,
        f"or 'untrained' (random weights, smoke tests only); default: the bundled "
        f"'{DEFAULT_WEIGHTS}' weights (any checkpoint's own voxel size is used)",
    )
    r.add_argument(
        "--estimator",
        choices=ESTIMATORS,
        default="fsr",
        help="pose estimator on the network's correspondences (default: fsr)",
    )
    r.add_argument(
        "--voxel-size",
        type=float,
        default=None,
        metavar="V",
        help="the size, in the input's units, that should match the model's voxel size "
        "(the clouds are rescaled; the transform is returned in input units)",
    )
    add_device(r)
    add_threads(r)
    r.add_argument("--out", default=None, metavar="T.txt|T.npy", help="write the 4x4 transform")
    r.add_argument(
        "--save-aligned",
        default=None,
        metavar="OUT.ply",
        help="write the source moved onto the reference (.ply or .npy)",
    )
    r.add_argument("--viz", default=None, metavar="OUT.png", help="write a figure of the registration")
    r.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    r.add_argument("--force", action="store_true", help="overwrite existing output files")

    d = sub.add_parser(
        "demo",
        help="register a built-in synthetic pair and compare with its ground truth",
        description="Register a built-in synthetic object pair with the bundled "
        "weights, print the estimate vs the ground truth (RRE, RTE, RR) "
        "and optionally write a figure. CPU, no data needed.",
    )
    d.add_argument("--viz", default=None, metavar="demo.png", help="write a figure of the demo pair")
    d.add_argument("--estimator", choices=ESTIMATORS, default="fsr", help="pose estimator (default: fsr)")
    d.add_argument("--seed", type=int, default=0, help="which built-in pair (default: 0)")
    add_device(d, default="cpu")
    add_threads(d)
    d.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    d.add_argument("--force", action="store_true", help="overwrite an existing figure")

    sub.add_parser(
        "info",
        help="versions, build flags, threads and devices",
        description="Print the package version, C++ build type and flags, thread counts, "
        "OpenMP, torch / Open3D / numpy versions, CUDA devices and the "
        "bundled weights.",
    )
    # listed for the help; main() hands their argv to oaaformer.eval / oaaformer.train unchanged
    sub.add_parser(
        "eval",
        add_help=False,
        help="evaluate on a benchmark and print the paper's table "
        "(oaaformer eval --help; same as python -m oaaformer.eval)",
    )
    sub.add_parser(
        "train",
        add_help=False,
        help="train or fine-tune a model (oaaformer train --help; same as python -m oaaformer.train)",
    )

    w = sub.add_parser(
        "import-weights",
        help="convert official GeoTransformer weights into an oaaformer checkpoint",
        description="Convert an official GeoTransformer checkpoint (qinzheng93/GeoTransformer "
        "releases: geotransformer-{3dmatch,kitti,modelnet}.pth.tar, read with "
        "torch.load(weights_only=True)) into an oaaformer checkpoint of the "
        "all-modules-off configuration (the GeoTransformer baseline) of its preset, "
        "usable with --weights and train --init-weights.",
    )
    w.add_argument("src", help="official checkpoint ({'model': state_dict, ...})")
    w.add_argument("dst", help="oaaformer checkpoint to write (.pth)")
    w.add_argument(
        "--preset",
        choices=["3dmatch", "kitti", "modelnet"],
        default=None,
        help="the official experiment; default: detected from the keys and shapes",
    )
    w.add_argument("--force", action="store_true", help="overwrite DST if it exists")

    e = sub.add_parser(
        "export-weights",
        help="a training checkpoint as compact fp16 inference weights",
        description="Write the fp16 inference weights of a checkpoint (no optimiser state; the run's "
        "position travels along, so train --resume-weights can continue it), optionally "
        "split into parts; --join puts the parts together again.",
        epilog="examples:\n"
        "  oaaformer export-weights runs/objects/last.pth objects.pth\n"
        "  oaaformer export-weights runs/objects/last.pth out/objects --split-mb 15\n"
        "  oaaformer export-weights --join out/objects objects.pth\n"
        "  oaaformer export-weights runs/scenes/best.pth scenes.pth "
        "--set coarse_matching.tau=0.03",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    e.add_argument("src", help="checkpoint to export (with --join: the prefix of the parts)")
    e.add_argument("dst", help="weights file to write (.pth added if missing; with --split-mb the parts' prefix)")
    e.add_argument("--split-mb", type=float, default=None, metavar="MB", help="split the file into parts of MB MiB")
    e.add_argument("--join", action="store_true", help="join SRC.pth.part* (written by --split-mb) into DST")
    e.add_argument(
        "--protocol",
        default=None,
        metavar="PRESET",
        help="store this preset's pose and eval sections instead of the run's",
    )
    add_overrides(
        e,
        help="store these inference settings (sections coarse_matching, point_matching, pose, eval), "
        "e.g. --set coarse_matching.tau=0.03",
    )

    from oaaformer.bench import PAIRS, SECTIONS

    b = sub.add_parser(
        "bench",
        help="a short benchmark of the C++ ops and the network on built-in data",
        description="Time the C++ neighbourhood ops on a synthetic scene and the network forward "
        "by stage on a built-in synthetic pair; prints medians in ms. No data needed.",
    )
    b.add_argument(
        "--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS), help="what to run (default: both)"
    )
    b.add_argument("--repeats", type=int, default=5, metavar="N", help="timed runs per item (default: 5)")
    b.add_argument(
        "--points",
        type=int,
        default=200_000,
        metavar="N",
        help="points of the synthetic scene for the ops (default: 200000)",
    )
    b.add_argument(
        "--pair",
        choices=PAIRS,
        default="objects",
        help="built-in pair for the network: objects (717 points, fast) or scenes (3DMatch scale)",
    )
    add_weights(b, "default: the demo's weights for objects, 'scenes' for scenes")
    b.add_argument("--estimator", choices=ESTIMATORS, default=None, help="pose estimator (default: the model config's)")
    add_device(b, default="cpu")
    add_threads(b)
    b.add_argument("--json", action="store_true", help="print the results as JSON")
    return p


# ------------------------------------------------------------------------------------------ info


def collect_info() -> dict:
    """Everything ``oaaformer info`` reports, as a dict (also used in bug reports)."""
    import numpy as np
    import torch

    import oaaformer

    info = {
        "oaaformer": oaaformer.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "package_dir": str(Path(oaaformer.__file__).parent),
    }
    try:
        from oaaformer import _ext

        info["build"] = {
            "type": getattr(_ext, "build_type", "unknown"),
            "extension_version": getattr(_ext, "__version__", "unknown"),
            "openmp": bool(_ext.have_openmp()) if hasattr(_ext, "have_openmp") else None,
            "hardware_threads": int(_ext.hardware_threads()) if hasattr(_ext, "hardware_threads") else None,
        }
        for attr in ("compiler", "cplusplus", "simd", "cxx_flags", "build_flags", "eigen_version", "nanoflann_version"):
            if hasattr(_ext, attr):
                value = getattr(_ext, attr)
                value = value() if callable(value) else value
                info["build"][attr] = list(value) if isinstance(value, (list, tuple)) else value
    except ImportError as exc:
        info["build"] = {"error": f"C++ extension not importable: {exc}"}
    try:
        from oaaformer.ops import get_num_threads

        info["threads"] = {
            "ops": get_num_threads(),
            "torch": torch.get_num_threads(),
            "torch_interop": torch.get_num_interop_threads(),
            "OAAFORMER_NUM_THREADS": os.environ.get("OAAFORMER_NUM_THREADS"),
            "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
        }
    except (ImportError, ValueError) as exc:
        info["threads"] = {"torch": torch.get_num_threads(), "ops": f"unavailable ({exc})"}
    info["torch"] = str(torch.__version__)
    info["numpy"] = np.__version__
    cuda = {"available": torch.cuda.is_available(), "torch_cuda": torch.version.cuda}
    if cuda["available"]:
        cuda["devices"] = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
    info["cuda"] = cuda
    try:
        import open3d

        info["open3d"] = open3d.__version__
    except ImportError:
        info["open3d"] = None
    try:
        import matplotlib

        info["matplotlib"] = matplotlib.__version__
    except ImportError:
        info["matplotlib"] = None
    from oaaformer.pretrained import bundled_weights

    info["bundled_weights"] = {name: str(path) for name, path in bundled_weights().items()}
    from oaaformer.config import available_presets

    info["presets"] = available_presets()
    return info


def _cmd_info(args) -> int:
    info = collect_info()
    b = info["build"]
    t = info["threads"]
    lines = [
        f"oaaformer {info['oaaformer']}  ({info['package_dir']})",
        f"python     {info['python']} on {info['platform']}",
    ]
    if "error" in b:
        lines.append(f"build      {b['error']}")
    else:
        extra = ""
        if "compiler" in b:
            comp = str(b["compiler"])
            # GCC's __VERSION__ is just the number; Clang's names itself
            extra += f", compiler {'GCC ' + comp if comp[:1].isdigit() else comp}"
        if "cplusplus" in b:
            extra += f", C++ {b['cplusplus']}"
        if "simd" in b:
            extra += f", compile-time SIMD {'/'.join(b['simd']) or 'baseline only'}"
        extra += "".join(f", {k} {b[k]}" for k in ("cxx_flags", "build_flags") if k in b)
        lines.append(
            f"build      {b['type']}, extension {b['extension_version']}, "
            f"OpenMP {'yes' if b['openmp'] else 'no'}{extra}"
        )
    lines.append(
        f"threads    ops {t.get('ops')}, torch {t.get('torch')} (hardware "
        f"{b.get('hardware_threads', '?')}; OAAFORMER_NUM_THREADS={t.get('OAAFORMER_NUM_THREADS')}, "
        f"OMP_NUM_THREADS={t.get('OMP_NUM_THREADS')})"
    )
    lines.append(f"torch      {info['torch']}")
    cuda = info["cuda"]
    lines.append(
        "cuda       "
        + (
            f"yes: {', '.join(cuda['devices'])} (CUDA {cuda['torch_cuda']})"
            if cuda["available"]
            else f"no (torch built with CUDA {cuda['torch_cuda'] or 'none'})"
        )
    )
    no_o3d = 'not installed (FPFH, RANSAC, KITTI ICP cache: pip install "oaaformer[open3d]")'
    no_mpl = 'not installed (--viz figures: pip install "oaaformer[viz]")'
    lines.append(f"open3d     {info['open3d'] or no_o3d}")
    lines.append(f"numpy      {info['numpy']}; matplotlib {info['matplotlib'] or no_mpl}")
    lines.append(
        "weights    "
        + (
            ", ".join(f"{k} ({v})" for k, v in info["bundled_weights"].items())
            or "none bundled yet (pass --weights CHECKPOINT.pth)"
        )
    )
    lines.append(f"presets    {', '.join(info['presets'])}")
    print("\n".join(lines))
    return 0


# -------------------------------------------------------------------------------------- outputs


def _check_outputs(args, names: Sequence[str]) -> None:
    """Refuse existing outputs (without --force) and bad extensions before any work is done."""
    from oaaformer.io import WRITE_EXTENSIONS

    allowed = {"out": TRANSFORM_EXTENSIONS, "save_aligned": WRITE_EXTENSIONS, "viz": (".png",)}
    flags = {"out": "--out", "save_aligned": "--save-aligned", "viz": "--viz"}
    seen = {}
    for name in names:
        value = getattr(args, name, None)
        if value is None:
            continue
        path = Path(value)
        if path.suffix.lower() not in allowed[name]:
            raise UsageError(f"oaaformer: {flags[name]} {value!r} must end in {' or '.join(allowed[name])}")
        if path.exists() and not args.force:
            raise FileExistsError(f"oaaformer: {flags[name]} {value!r} exists; pass --force to overwrite it")
        if path.is_dir():
            raise IsADirectoryError(f"oaaformer: {flags[name]} {value!r} is a directory")
        if not path.parent.exists():
            raise FileNotFoundError(f"oaaformer: {flags[name]} folder {str(path.parent)!r} does not exist")
        from oaaformer.io.outputs import check_writable_dir

        check_writable_dir(path.parent, f"oaaformer: {flags[name]} {value!r}")
        key = path.resolve()
        if key in seen:
            raise UsageError(f"oaaformer: {flags[seen[key]]} and {flags[name]} name the same file {value!r}")
        seen[key] = name


def _check_extras(args, command: str) -> None:
    """The optional dependencies the chosen options need, before any work is done: matplotlib for
    --viz (the ``viz`` extra), Open3D for --estimator ransac (the ``open3d`` extra)."""
    from oaaformer.errors import require_extra

    if getattr(args, "viz", None):
        require_extra("matplotlib", f"oaaformer {command} --viz")
    if getattr(args, "estimator", None) == "ransac":
        require_extra("open3d", f"oaaformer {command} --estimator ransac")


def _write_transform(path: Path, T) -> None:
    import numpy as np

    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp{path.suffix}")
    try:
        if path.suffix.lower() == ".npy":
            np.save(tmp, np.asarray(T, dtype=np.float64))
        else:
            np.savetxt(
                tmp,
                np.asarray(T, dtype=np.float64),
                fmt="%.10f",
                header="4x4 rigid transform, source -> reference (ref = T @ [src; 1])",
            )
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _format_matrix(T) -> str:
    return "\n".join("  " + " ".join(f"{v: .6f}" for v in row) for row in T)


def _print_result(res, header: str | None = None) -> None:
    lines = []
    if header:
        lines.append(header)
    lines.append("transform (source -> reference):")
    lines.append(_format_matrix(res.transform))
    lines.append(res.summary())
    print("\n".join(lines))


class _LiveWarnings(warnings.catch_warnings):
    """Print each warning on stderr as it is issued (a units warning must not wait for a long
    registration to finish); every OAAFormerWarning is shown, repeats included."""

    def __enter__(self):
        super().__enter__()
        from oaaformer.errors import OAAFormerWarning

        warnings.simplefilter("always", OAAFormerWarning)

        def show(message, category, filename, lineno, file=None, line=None):
            print(f"warning: {message}", file=sys.stderr, flush=True)

        warnings.showwarning = show
        return self


def _device(args, prog: str):
    """Resolve ``--device`` before any work (a bad value: UsageError)."""
    from oaaformer.device import resolve_device

    return resolve_device(args.device, prog, UsageError, flag="--device")


# ------------------------------------------------------------------------------------- register


def _cmd_register(args) -> int:
    import numpy as np

    from oaaformer import api
    from oaaformer.io import read_points, write_points

    _check_outputs(args, ("out", "save_aligned", "viz"))
    _check_extras(args, "register")
    if args.voxel_size is not None and not (args.voxel_size > 0 and np.isfinite(args.voxel_size)):
        raise UsageError(f"oaaformer register: --voxel-size must be a positive number, got {args.voxel_size}")
    device = _device(args, "oaaformer register")
    t0 = time.perf_counter()
    src = read_points(args.src)
    ref = read_points(args.ref)
    t_load = time.perf_counter() - t0
    with _LiveWarnings():
        res = api.register(
            src, ref, weights=args.weights, estimator=args.estimator, voxel_size=args.voxel_size, device=device
        )
    res.timings = {"load": t_load, **res.timings}
    if args.out:
        _write_transform(Path(args.out), res.transform)
    if args.save_aligned:
        write_points(args.save_aligned, res.apply(src), overwrite=args.force)
    if args.viz:
        from oaaformer.viz import render_result

        render_result(
            args.viz,
            res,
            title=f"{Path(args.src).name} -> {Path(args.ref).name}"
            + ("  [UNTRAINED MODEL]" if not res.trained else ""),
        )
    if args.json:
        out = res.to_dict()
        out["inputs"] = {"src": str(args.src), "ref": str(args.ref)}
        out["outputs"] = {k: getattr(args, k) for k in ("out", "save_aligned", "viz") if getattr(args, k)}
        print(json.dumps(out, indent=2))
    else:
        _print_result(res, f"oaaformer register {args.src} {args.ref}")
        for flag, value in (("transform", args.out), ("aligned source", args.save_aligned), ("figure", args.viz)):
            if value:
                print(f"wrote {flag}: {value}")
    return 0


# ----------------------------------------------------------------------------------------- demo


def _cmd_demo(args) -> int:
    from oaaformer.demo import run_demo

    _check_outputs(args, ("viz",))
    _check_extras(args, "demo")
    device = _device(args, "oaaformer demo")
    with _LiveWarnings():
        demo = run_demo(seed=args.seed, estimator=args.estimator, device=device)
    res, m = demo["result"], demo["metrics"]
    label = "" if res.trained else "  [UNTRAINED MODEL: random weights, the estimate is meaningless]"
    if args.viz:
        from oaaformer.viz import render_result

        render_result(
            args.viz,
            res,
            demo["src"],
            demo["ref"],
            gt_transform=demo["gt_transform"],
            inlier_radius=demo["inlier_radius"],
            title=f"oaaformer demo: built-in synthetic object pair {args.seed}{label}",
        )
    if args.json:
        out = res.to_dict()
        out["demo"] = {"seed": args.seed, "gt_transform": demo["gt_transform"].tolist(), **m}
        out["outputs"] = {"viz": args.viz} if args.viz else {}
        print(json.dumps(out, indent=2))
        return 0
    header = (
        f"oaaformer demo: built-in synthetic object pair {args.seed} "
        f"({len(demo['src'])} source / {len(demo['ref'])} reference points), "
        f"weights: {res.weights}{label}"
    )
    _print_result(res, header)
    print("ground truth:")
    print(_format_matrix(demo["gt_transform"]))
    print(
        f"vs ground truth: RRE {m['rre']:.3f} deg, RTE {m['rte']:.4f} (object units), "
        f"registered (RRE < {m['rre_threshold']} deg and RTE < {m['rte_threshold']}): "
        f"{'yes' if m['registered'] else 'no'}  -> RR {100.0 * m['registered']:.0f}% on 1 pair"
    )
    if args.viz:
        print(f"wrote figure: {args.viz}")
    return 0


def _cmd_import_weights(args) -> int:
    from oaaformer.io.geotransformer_weights import GeoTransformerWeightsError, import_geotransformer_weights

    dst = Path(args.dst)
    if dst.exists() and not args.force:
        raise FileExistsError(f"import-weights: {str(dst)!r} exists (pass --force to overwrite)")
    try:
        path = import_geotransformer_weights(args.src, dst, preset=args.preset)
    except GeoTransformerWeightsError as exc:
        raise UsageError(str(exc)) from None
    from oaaformer.io import load_checkpoint

    ckpt = load_checkpoint(path)
    info = ckpt["extra"]["imported_from"]
    print(
        f"wrote {path}: GeoTransformer {info['preset']} weights ({len(ckpt['model'])} tensors, "
        f"source sha256 {info['sha256'][:16]}) as the all-modules-off '{ckpt['config_name']}' config; "
        f"use --weights {path} (register, eval) or --init-weights {path} (train)"
    )
    return 0


def _cmd_export_weights(args) -> int:
    from oaaformer.io.export import export_weights, join_parts

    if args.join:
        if args.split_mb is not None or args.protocol or args.overrides:
            raise UsageError("oaaformer export-weights: --join takes no --split-mb, --protocol or --set")
        join_parts(args.src, args.dst)
        return 0
    if args.split_mb is not None and not args.split_mb > 0:
        raise UsageError(f"oaaformer export-weights: --split-mb must be a positive number, got {args.split_mb}")
    try:
        export_weights(args.src, args.dst, args.split_mb, args.protocol, args.overrides)
    except ValueError as exc:  # an unknown or ill-typed --set key, a preset that does not exist
        if isinstance(exc, _input_error_types()):
            raise
        raise UsageError(f"oaaformer export-weights: {exc}") from None
    return 0


def _cmd_bench(args) -> int:
    from oaaformer.bench import run_bench

    for flag, value, minimum in (("--repeats", args.repeats, 1), ("--points", args.points, 100)):
        if value < minimum:
            raise UsageError(f"oaaformer bench: {flag} must be >= {minimum}, got {value}")
    _check_extras(args, "bench")
    device = _device(args, "oaaformer bench")
    with _LiveWarnings():
        result = run_bench(
            args.sections,
            repeats=args.repeats,
            points=args.points,
            pair=args.pair,
            weights=args.weights,
            device=device,
            estimator=args.estimator,
        )
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "report"}, indent=2))
    else:
        print(result["report"])
    return 0


def _delegate(command: str, argv: list[str]) -> int:
    """``oaaformer eval|train ARGS``: the module's own ``main`` with ``ARGS`` and this command's name."""
    import importlib

    module = importlib.import_module(DELEGATED[command])
    return module.main(argv, prog=f"oaaformer {command}")


# ----------------------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    debug = os.environ.get("OAAFORMER_DEBUG", "") not in ("", "0")
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    if argv and argv[0] in DELEGATED:  # its own parser, errors and exit codes
        return _delegate(argv[0], argv[1:])
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        command = {
            "register": _cmd_register,
            "demo": _cmd_demo,
            "info": _cmd_info,
            "import-weights": _cmd_import_weights,
            "export-weights": _cmd_export_weights,
            "bench": _cmd_bench,
        }[args.command]
        threads = getattr(args, "threads", None)
        message = check_threads(threads)
        if message:
            raise UsageError(f"oaaformer {args.command}: {message}")
        with using_threads(threads):  # restored afterwards: main() may run inside a larger program
            return command(args)
    except KeyboardInterrupt:
        print("oaaformer: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if debug or not isinstance(exc, _input_error_types()):
            raise
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        return 2


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, OSError) and exc.filename and str(exc.filename) not in text:
        text = f"{text}: {exc.filename}"
    return text


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

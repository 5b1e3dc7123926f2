"""``oaaformer eval`` (also ``python -m oaaformer.eval``): evaluate on a benchmark and print the
paper's table.

Examples::

    oaaformer eval --benchmark 3dmatch --data-root data/3DMatch     # bundled indoor weights
    oaaformer eval --benchmark 3dlomatch --data-root data/3DMatch --scenes 7-scenes-redkitchen
    oaaformer eval --benchmark 3dmatch --data-root data/3DMatch --method fpfh   # FPFH + RANSAC-50k
    oaaformer eval --benchmark 3dmatch --data-root data/3DMatch --weights w.pth \\
        --estimator ransac --samples 5000
    oaaformer eval --benchmark 3dmatch --rotated --data-root data/3DMatch --weights w.pth \\
        --estimator fsr          # re-uses the cached network outputs of any earlier run
    oaaformer eval --benchmark synthetic --config tiny --max-pairs 4   # untrained smoke run
    oaaformer eval --benchmark kitti --data-root data/kitti --method fpfh --estimator fsr
    oaaformer eval --combine eval_results/3dmatch_*.json eval_results/3dlomatch_*.json

Writes ``--out`` (JSON, default ``eval_results/<benchmark>_<method>_<estimator>_<samples>.json``)
plus ``<stem>.csv`` (summary), ``<stem>_pairs.csv`` (per pair) and ``<stem>_scenes.csv`` (per
scene). Network outputs are cached under ``--cache-dir`` (default ``.eval_cache/`` next to the
output), so re-running with another estimator or #samples does not re-run the network.
"""

from __future__ import annotations

import argparse
import sys

from .cli_options import add_device, add_overrides, add_threads, add_weights, check_threads, using_threads
from .evaluation.benchmarks import BENCHMARKS
from .evaluation.errors import EvalError
from .evaluation.pose import SAMPLE_COUNTS
from .evaluation.runner import METHODS, EvalOptions
from .registration.estimate import ESTIMATORS

PROG = "python -m oaaformer.eval"


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise EvalError(message)


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    p = _Parser(
        prog=prog,
        description="Evaluate OAAFormer (or the FPFH baseline) on a registration "
        "benchmark and print the paper's table.",
    )
    p.add_argument("--benchmark", metavar="NAME", help="one of: " + ", ".join(BENCHMARKS))
    p.add_argument(
        "--rotated",
        action="store_true",
        help="rotated 3DMatch / 3DLoMatch: each fragment turned by its own random rotation "
        "(seeded), the estimate un-rotated before scoring",
    )
    p.add_argument(
        "--data-root",
        metavar="PATH",
        help="dataset folder (not needed for synthetic*); 3dmatch: GeoTransformer's layout "
        "(data/test/<scene>, metadata/benchmarks) or Predator's (test/<scene> + benchmarks/); "
        "pairs whose fragments are absent are skipped and counted per scene",
    )
    p.add_argument(
        "--scenes",
        nargs="+",
        metavar="SCENE",
        help="3dmatch / 3dlomatch: evaluate only these scenes (space or comma separated)",
    )
    p.add_argument(
        "--benchmarks-dir",
        metavar="PATH",
        help="3dmatch / 3dlomatch: the folder holding 3DMatch/<scene>/gt.log and 3DLoMatch/ "
        "(default: found under the data root)",
    )
    add_weights(
        p,
        "default: the bundled weights for the benchmark (3dmatch / 3dlomatch: the indoor "
        "default), else (synthetic* only) an untrained model (smoke mode)",
    )
    p.add_argument(
        "--estimator",
        metavar="NAME",
        help="one of: " + ", ".join(ESTIMATORS) + " (default: the config's pose.method; fpfh: ransac)",
    )
    p.add_argument(
        "--samples",
        type=int,
        default=5000,
        metavar="N",
        help="keep the top-N correspondences by score: " + ", ".join(map(str, SAMPLE_COUNTS)) + " (default 5000)",
    )
    add_device(p)
    add_threads(p)
    p.add_argument("--max-pairs", type=int, metavar="N", help="evaluate only the first N pairs")
    p.add_argument("--out", metavar="FILE.json", help="results JSON (CSV files are written next to it)")
    p.add_argument("--method", default="oaaformer", metavar="NAME", help="one of: " + ", ".join(METHODS))
    p.add_argument("--config", metavar="NAME|YAML", help="config preset or YAML (default: the benchmark's)")
    add_overrides(p, example="eval.inlier_radius=0.1")
    p.add_argument("--cache-dir", metavar="DIR", help="model-output cache (default: .eval_cache next to --out)")
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the cache")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--combine",
        nargs="+",
        metavar="RESULT.json",
        help="print one table over earlier results (e.g. the four T-main columns) and exit",
    )
    return p


def parse_options(argv: list[str] | None = None, prog: str = PROG) -> EvalOptions:
    a = build_parser(prog).parse_args(argv)
    if a.benchmark is None:
        raise EvalError("the following arguments are required: --benchmark")
    return EvalOptions(
        benchmark=a.benchmark,
        estimator=a.estimator,
        samples=a.samples,
        rotated=a.rotated,
        data_root=a.data_root,
        weights=a.weights,
        device=a.device,
        max_pairs=a.max_pairs,
        out=a.out,
        cache_dir=a.cache_dir,
        use_cache=not a.no_cache,
        method=a.method,
        config=a.config,
        overrides=tuple(a.overrides),
        progress=not a.no_progress,
        scenes=_split_scenes(a.scenes),
        benchmarks_dir=a.benchmarks_dir,
    )


def _split_scenes(values: list[str] | None) -> list[str] | None:
    if not values:
        return None
    names = [n.strip() for v in values for n in v.split(",") if n.strip()]
    if not names:
        raise EvalError("--scenes expected at least one scene name (e.g. --scenes 7-scenes-redkitchen)")
    return names


def _combine(paths: list[str], prog: str = PROG) -> str:
    import json

    from .evaluation.report import format_combined

    results = []
    for p in paths:
        try:
            with open(p) as fh:
                r = json.load(fh)
        except (OSError, ValueError) as exc:
            raise EvalError(f"--combine: cannot read results file {p!r}: {exc}") from None
        if not isinstance(r, dict) or "summary" not in r or "protocol" not in r:
            raise EvalError(f"--combine: {p!r} is not a results file written by {prog}")
        results.append(r)
    return format_combined(results)


def main(argv: list[str] | None = None, model_builder=None, prog: str = PROG) -> int:
    """CLI entry point; returns the exit status (0 ok, 2 bad input, 130 interrupted).

    ``prog`` names the command in help and messages (``oaaformer eval`` when run from the
    ``oaaformer`` command)."""
    from .evaluation.report import format_table
    from .evaluation.runner import run_evaluation

    try:
        args = build_parser(prog).parse_args(argv)
        message = check_threads(args.threads)
        if message:
            raise EvalError(message)
        if args.combine:
            print(_combine(args.combine, prog))
            return 0
        opts = parse_options(argv, prog)
        with using_threads(args.threads):  # restored afterwards: main() may run inside a larger program
            result = run_evaluation(opts, model_builder=model_builder)
    except EvalError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted (completed pairs stay in the cache)", file=sys.stderr)
        return 130
    print(format_table(result))
    outs = result.get("outputs")
    if outs:
        print(f"\nwrote {outs['json']}, {outs['csv']}, {outs['pairs_csv']}, {outs['scenes_csv']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

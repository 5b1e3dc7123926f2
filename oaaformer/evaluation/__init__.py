"""Benchmark evaluation behind ``python -m oaaformer.eval``: benchmark registry, output cache,
pose stage (#samples protocol), per-pair scoring and summaries, report writers."""

from .benchmarks import BENCHMARKS, BenchmarkSpec, get_benchmark
from .errors import EvalError
from .pose import ESTIMATORS, SAMPLE_COUNTS
from .runner import METHODS, EvalOptions, run_evaluation

__all__ = [
    "BENCHMARKS",
    "BenchmarkSpec",
    "get_benchmark",
    "EvalError",
    "ESTIMATORS",
    "SAMPLE_COUNTS",
    "METHODS",
    "EvalOptions",
    "run_evaluation",
]

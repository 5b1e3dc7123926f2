"""The options every ``oaaformer`` command spells the same way: ``--device``, ``--weights``,
``--threads`` and ``--set KEY=VALUE``.

``oaaformer register|demo|eval|train|bench`` (and their ``python -m`` forms) build their parsers
with these helpers, so a flag means the same everywhere and is checked in one place.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

__all__ = [
    "add_device",
    "add_weights",
    "add_threads",
    "add_overrides",
    "apply_threads",
    "check_threads",
    "using_threads",
    "overrides_of",
]

DEVICE_HELP = "cpu, cuda or cuda:N (default: cuda when available, else cpu)"


def add_device(parser: argparse.ArgumentParser, default: str | None = None, help: str | None = None) -> None:
    """``--device DEV``; the value is resolved by :func:`oaaformer.device.resolve_device`."""
    parser.add_argument(
        "--device",
        default=default,
        metavar="DEV",
        help=help or (DEVICE_HELP if default is None else f"cpu, cuda or cuda:N (default: {default})"),
    )


def add_weights(parser: argparse.ArgumentParser, default_help: str) -> None:
    """``--weights PATH|NAME``: a checkpoint file or a bundled name (:mod:`oaaformer.pretrained`)."""
    parser.add_argument(
        "--weights",
        default=None,
        metavar="PATH|NAME",
        help="checkpoint .pth or a bundled name (e.g. 'indoor', 'objects'); " + default_help,
    )


def add_threads(parser: argparse.ArgumentParser) -> None:
    """``--threads N``: CPU threads of torch and of the C++ ops (default: their defaults)."""
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        metavar="N",
        help="CPU threads for torch and the C++ ops (default: all cores, or OAAFORMER_NUM_THREADS / OMP_NUM_THREADS)",
    )


def add_overrides(
    parser: argparse.ArgumentParser, example: str = "coarse_matching.tau=0.03", help: str | None = None
) -> None:
    """``--set KEY=VALUE [KEY=VALUE ...]``, repeatable, collected in ``args.overrides``."""
    parser.add_argument(
        "--set",
        dest="overrides",
        action="extend",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help=help or f"config override, repeatable (e.g. --set {example})",
    )


def check_threads(threads: int | None) -> str | None:
    """The error message for a bad ``--threads`` value (without the command's name), else None."""
    if threads is not None and threads < 1:
        return f"--threads must be >= 1, got {threads}"
    return None


def apply_threads(threads: int | None) -> None:
    """Set torch's and the C++ ops' thread counts (nothing when ``threads`` is None)."""
    if threads is None:
        return
    import torch

    from oaaformer.ops import set_num_threads

    torch.set_num_threads(int(threads))
    set_num_threads(int(threads))


@contextmanager
def using_threads(threads: int | None) -> Iterator[None]:
    """:func:`apply_threads` for the duration of a command, then the previous thread counts again
    (a command's ``main`` may run inside a larger program, or many times in one test session)."""
    if threads is None:
        yield
        return
    import torch

    from oaaformer.ops import _threads

    before_torch, before_ops = torch.get_num_threads(), _threads._requested
    apply_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before_torch)
        _threads.set_num_threads(before_ops)


def overrides_of(args: argparse.Namespace, extra: Sequence[str] = ()) -> list:
    """``--set`` values plus any positional overrides, in command-line order of the two groups."""
    return list(getattr(args, "overrides", []) or []) + list(extra)

"""``oaaformer train`` (also ``python -m oaaformer.train``): train OAAFormer on a benchmark or the
built-in synthetic data.

Examples::

    oaaformer train --config synthetic --out runs/objects
    oaaformer train --config 3dmatch --data-root /data/3DMatch --out runs/3dm --device cuda
    oaaformer train --config synthetic --out runs/objects --resume
    oaaformer train --config synthetic --out runs/ft --init-weights objects train.lr=5e-5
    torchrun --nproc_per_node=4 -m oaaformer.train --config synthetic --out runs/objects-ddp

Extra ``key=value`` arguments (or ``--set key=value``) override the config
(``train.lr=5e-5 soft_matching=false``).

Stopping: Ctrl-C or SIGTERM lets the running step finish, saves it to <out>/last.pth and exits
with 130; --resume then continues exactly as an uninterrupted run would. A second signal during
a step stops at once (that step is not saved).

Exit codes: 0 done; 2 bad arguments, config, checkpoint or --out folder (one line on stderr,
nothing written); 130 interrupted (checkpoint saved); 1 an internal error (traceback).
"""

from __future__ import annotations

import argparse
import gc
import signal
import sys
from functools import partial
from pathlib import Path

from .cli_options import add_device, add_overrides, add_threads, check_threads, overrides_of, using_threads

PROG = "python -m oaaformer.train"


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--config",
        required=True,
        help="preset (3dmatch, kitti, modelnet, synthetic, synthetic-scenes, tiny) or a YAML path",
    )
    p.add_argument("--data-root", default=None, help="dataset root (not needed for synthetic presets)")
    p.add_argument("--out", required=True, help="run folder (checkpoints, logs, TensorBoard)")
    p.add_argument("--resume", action="store_true", help="continue from <out>/last.pth")
    p.add_argument(
        "--init-weights",
        default=None,
        metavar="W",
        help="fine-tune: start from these model weights (a checkpoint, exported weights or a bundled "
        "name such as 'objects'); fresh optimiser and schedule; ignored with --resume",
    )
    p.add_argument(
        "--resume-weights",
        default=None,
        metavar="W",
        help="continue a run from compact weights that record its position (oaaformer export-weights "
        "output) when the full last.pth is not at hand: same config, step, schedule and data order; "
        "the optimiser's moments start afresh",
    )
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many optimiser steps in total")
    p.add_argument("--batch-size", type=int, default=None, help="pairs per process and step")
    add_device(p)
    add_threads(p)
    p.add_argument("--workers", type=int, default=None, help="DataLoader workers per process")
    p.add_argument(
        "--time-limit",
        type=float,
        default=None,
        help="stop cleanly (checkpoint saved) after this many seconds; resume later with --resume",
    )
    p.add_argument("--checkpoint-every", type=int, default=200, help="steps between last.pth saves")
    p.add_argument("--log-every", type=int, default=10, help="steps between log lines / scalars (and step 1)")
    p.add_argument("--no-progress", action="store_true")
    add_overrides(p, example="train.lr=5e-5")
    p.add_argument("extra_overrides", nargs="*", metavar="KEY=VALUE", help="config overrides, as --set")
    return p


def _fail(message: str, prog: str = PROG) -> None:
    print(f"{prog}: error: {message}", file=sys.stderr)
    sys.exit(2)


def _raise_keyboard_interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv=None, prog: str = PROG) -> int:
    """Entry point; returns the exit code (bad input exits 2 through ``SystemExit``).

    ``prog`` names the command in help and messages (``oaaformer train`` when run from the
    ``oaaformer`` command)."""
    fail = partial(_fail, prog=prog)
    # overrides may come before, between or after the options
    args = build_parser(prog).parse_intermixed_args(argv)

    from .config import apply_overrides, load_config
    from .device import resolve_device

    try:
        device = str(resolve_device(args.device, None, ValueError, flag="--device"))
    except ValueError as exc:
        fail(str(exc))
    if check_threads(args.threads):
        fail(check_threads(args.threads))
    if args.init_weights and args.resume_weights:
        fail("--init-weights (fine-tune, fresh schedule) and --resume-weights (continue a run) exclude each other")
    for flag, value, minimum in (
        ("--epochs", args.epochs, 1),
        ("--max-steps", args.max_steps, 1),
        ("--batch-size", args.batch_size, 1),
        ("--workers", args.workers, 0),
        ("--checkpoint-every", args.checkpoint_every, 1),
        ("--log-every", args.log_every, 1),
    ):
        if value is not None and value < minimum:
            fail(f"{flag} must be >= {minimum}, got {value}")
    if args.time_limit is not None and not args.time_limit > 0:
        fail(f"--time-limit must be a positive number of seconds, got {args.time_limit}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        fail(f"--out {str(out)!r} is a file; expected a run folder")
    from .io.outputs import OutputLocationError, check_writable_dir

    try:  # before any work: a run that cannot save its checkpoints is lost
        check_writable_dir(out, f"--out {str(out)!r}", may_create=True)
    except OutputLocationError as exc:
        fail(str(exc))
    if out.exists() and (out / "last.pth").exists() and not args.resume:
        fail(f"{out} already holds a run (last.pth); pass --resume to continue it or choose another --out")
    try:
        cfg = load_config(args.config)
        overrides = overrides_of(args, args.extra_overrides)
        if args.batch_size is not None:
            overrides.append(f"train.batch_size={args.batch_size}")
        if args.workers is not None:
            overrides.append(f"train.num_workers={args.workers}")
        cfg = apply_overrides(cfg, overrides)
    except (ValueError, FileNotFoundError) as exc:
        fail(str(exc))
    with using_threads(args.threads):  # restored afterwards: main() may run inside a larger program
        return _fit(args, cfg, out, device, prog, fail)


def _fit(args, cfg, out: Path, device: str, prog: str, fail) -> int:
    """Build the trainer and run it, with SIGTERM handled like Ctrl-C; the exit code."""
    from .engine.distributed import cleanup, init_distributed
    from .engine.trainer import Trainer

    # a scheduler's SIGTERM (preemption) is handled like Ctrl-C: checkpoint, then exit
    previous_sigterm = signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)
    info = init_distributed(device)
    if device.startswith("cuda") and info.enabled:
        device = f"cuda:{info.gpu}"
    trainer = None
    try:
        trainer = Trainer(
            cfg,
            out,
            device=device,
            data_root=args.data_root,
            resume=args.resume,
            dist_info=info,
            max_steps=args.max_steps,
            time_limit=args.time_limit,
            checkpoint_every=args.checkpoint_every,
            log_every=args.log_every,
            progress=not args.no_progress,
            init_weights=None if args.resume else args.init_weights,
            resume_weights=None if args.resume else args.resume_weights,
        )
        trainer.fit(epochs=args.epochs)
    except KeyboardInterrupt:
        saved = trainer is not None and trainer.interrupt_checkpoint is not None
        if saved:
            print(f"{prog}: interrupted; checkpoint saved in {out}/last.pth (resume with --resume)", file=sys.stderr)
        else:
            print(
                f"{prog}: interrupted; no checkpoint written by this run"
                + (
                    f" ({out}/last.pth keeps the previous save; resume with --resume)"
                    if (out / "last.pth").is_file()
                    else ""
                ),
                file=sys.stderr,
            )
        return 130
    except (ValueError, FileNotFoundError) as exc:
        fail(str(exc))
    finally:
        # DDP's reducer holds the process group and may hold gloo work with tensors: release it
        # (while the interpreter is fully alive) before the group goes, so that nothing of gloo is
        # torn down during interpreter finalisation (a rare SIGABRT at exit otherwise)
        del trainer
        gc.collect()
        cleanup(info)
        signal.signal(signal.SIGTERM, previous_sigterm)  # main() may run inside a larger program
    return 0


if __name__ == "__main__":
    sys.exit(main())

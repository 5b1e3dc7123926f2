#!/usr/bin/env python3
"""Can a config's network memorise one training pair? The sharpest cheap test of a training setup.

Trains on one fixed, unaugmented synthetic pair (batch 1, fp32, no validation) and prints the loss
terms every few steps. A healthy setup drives the overlap BCE far below ln 2 = 0.69 and the coarse
circle loss below its ~1.0 "orthogonal features" plateau within tens of steps; a setup that
stalls here will not learn from real data either. Not a test; results go to docs/benchmarks.md.

    python tools/overfit_pair.py --config tiny --kind objects --lr 1e-3 --steps 60
    python tools/overfit_pair.py --config tiny-scenes --kind scenes --lr 1e-4 --steps 40
"""

from __future__ import annotations

import argparse
import tempfile
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="tiny-scenes", help="config preset (default tiny-scenes)")
    ap.add_argument("--kind", choices=("objects", "scenes"), default="scenes", help="synthetic pair kind")
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--every", type=int, default=5, help="print every N steps")
    ap.add_argument("--seed", type=int, default=5, help="seed of the pair (train split, index 0)")
    ap.add_argument(
        "overrides", nargs="*", help="config overrides key=value (e.g. backbone.neighbor_limits=[34,31,32,33])"
    )
    args = ap.parse_args()
    if args.steps < 1 or args.lr <= 0:
        ap.error("--steps expected >= 1 and --lr > 0")
    from oaaformer.config import load_config
    from oaaformer.data import SyntheticPairs
    from oaaformer.engine.trainer import Trainer

    pair = SyntheticPairs(
        args.kind, "all" if args.kind == "scenes" else "normal", num_pairs=1, seed=args.seed, split="train"
    )[0]
    data = [pair]  # a list is a map-style dataset
    cfg = load_config(args.config, "train.num_workers=0", f"train.lr={args.lr}", *args.overrides)
    with tempfile.TemporaryDirectory() as run:
        trainer = Trainer(
            cfg, run, device="cpu", train_dataset=data, val_dataset=data, progress=False, checkpoint_every=10**9
        )
        started = time.perf_counter()
        for step in range(1, args.steps + 1):
            out = trainer.train_step(next(iter(trainer._loader(data, None, 1, 0))))
            if step == 1 or step % args.every == 0:
                terms = " ".join(f"{k} {float(out[k]):.3f}" for k in ("loss", "coarse", "fine", "overlap") if k in out)
                print(f"step {step:4d}  {terms}  ({time.perf_counter() - started:.0f} s)", flush=True)


if __name__ == "__main__":
    main()

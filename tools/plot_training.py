#!/usr/bin/env python3
"""Plot training curves from ``<run>/history.jsonl`` into a PNG.

One run: loss terms per step and validation RR/IR/FMR after each epoch. Several runs (an ablation under
the same budget): total loss per step and validation RR/IR per epoch of each run, overlaid.

    python tools/plot_training.py runs/objects-tiny docs/figures/objects-tiny-training.png
    python tools/plot_training.py runs/full runs/geotr docs/figures/ablation-full-vs-geotr.png --labels OAAFormer GeoTr
    python tools/plot_training.py runs/c4e4 runs/w4e4 docs/figures/warmup-collapse.png --key coarse_spread --log-y

``--key`` overlays one logged quantity of each run (e.g. ``coarse_spread``) with the learning rate
beside it instead of the validation panel.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def smooth(values, window: int):
    if len(values) < window:
        return np.asarray(values)
    kernel = np.ones(window) / window
    return np.convolve(values, kernel, mode="valid")


def load(run: Path):
    records = [json.loads(line) for line in (run / "history.jsonl").read_text().splitlines() if line]
    return [r for r in records if r["tag"] == "train"], [r for r in records if r["tag"] == "val"]


def plot_losses(ax, train, keys, window, label_prefix=""):
    steps = np.array([r["step"] for r in train])
    for key in keys:
        vals = [r[key] for r in train if key in r]
        if vals and any(v != 0 for v in vals):
            sm = smooth(vals, window)
            ax.plot(steps[len(steps) - len(sm) :], sm, label=label_prefix + key)


def plot_validation(ax, val, keys, label_prefix="", **style):
    if not val:
        return
    # at the step it ran (older histories without one: the epoch), so it lines up with the losses
    x = [r.get("step", r["epoch"]) for r in val]
    for key in keys:
        if key in val[0]:
            ax.plot(x, [100 * r[key] for r in val], marker="o", label=label_prefix + key, **style)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("paths", nargs="+", metavar="RUN... OUT.png", help="run folder(s), then the PNG to write")
    p.add_argument("--labels", nargs="+", help="one label per run (default: folder names)")
    p.add_argument("--window", type=int, default=20, help="moving-average window over logged steps")
    p.add_argument("--key", default=None, help="overlay this logged quantity of each run, with the lr beside it")
    p.add_argument("--log-y", action="store_true", help="logarithmic y axis on the left panel")
    a = p.parse_args()
    if len(a.paths) < 2:
        p.error("give at least one run folder and the output PNG")
    runs, out = [Path(x) for x in a.paths[:-1]], Path(a.paths[-1])
    labels = a.labels or [r.name for r in runs]
    if len(labels) != len(runs):
        p.error(f"--labels: expected {len(runs)} labels, got {len(labels)}")
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    if a.key:
        for run, label in zip(runs, labels):
            train, _ = load(run)
            plot_losses(axes[0], train, (a.key,), a.window, label_prefix=f"{label} ")
            axes[1].plot([r["step"] for r in train if "lr" in r], [r["lr"] for r in train if "lr" in r], label=label)
        title = f"{a.key} per run"
    elif len(runs) == 1:
        train, val = load(runs[0])
        plot_losses(axes[0], train, ("loss", "coarse", "fine", "overlap"), a.window)
        plot_validation(axes[1], val, ("RR", "IR", "FMR"))
        title = f"training curves: {labels[0]}"
    else:
        for run, label in zip(runs, labels):
            train, val = load(run)
            plot_losses(axes[0], train, ("loss",), a.window, label_prefix=f"{label} ")
            plot_validation(axes[1], val, ("RR",), label_prefix=f"{label} ")
            plot_validation(axes[1], val, ("IR",), label_prefix=f"{label} ", linestyle="--")
        title = "training curves: " + " vs ".join(labels)
    axes[0].set_xlabel("step")
    axes[0].set_ylabel(f"{a.key or 'training loss'} (moving average of {a.window} logged steps)")
    if a.log_y:
        axes[0].set_yscale("log")
    axes[1].set_xlabel("step" if a.key else "step (validation after each epoch)")
    axes[1].set_ylabel("learning rate" if a.key else "validation (%)")
    for ax in axes:
        ax.legend()
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

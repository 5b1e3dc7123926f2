#!/usr/bin/env python3
"""Rewrite a checkpoint in the current format (content hash, RNG states as plain data), keeping its
parameters, config, training position and every other entry.

    python tools/upgrade_checkpoint.py oaaformer/weights/scenes.pth            # in place
    python tools/upgrade_checkpoint.py runs/objects/last.pth runs/objects/last-v2.pth

The file is read with the restricted loader (no code from it runs), written atomically, and read
back: the tool fails unless every tensor, number and string of the old file comes back equal
(tensors bit for bit).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _same(a, b, where: str = "ckpt") -> None:
    """Raise AssertionError naming the first place where ``a`` and ``b`` (nested) differ; tensors and
    numpy arrays compare bit for bit (dtype, shape, bytes)."""
    import numpy as np
    import torch

    if isinstance(a, (torch.Tensor, np.ndarray)) or isinstance(b, (torch.Tensor, np.ndarray)):
        ta = torch.as_tensor(np.asarray(a)) if isinstance(a, np.ndarray) else a
        tb = torch.as_tensor(np.asarray(b)) if isinstance(b, np.ndarray) else b
        if not (isinstance(ta, torch.Tensor) and isinstance(tb, torch.Tensor)):
            raise AssertionError(f"{where}: {type(a).__name__} vs {type(b).__name__}")
        if ta.dtype != tb.dtype or ta.shape != tb.shape:
            raise AssertionError(f"{where}: {ta.dtype}{tuple(ta.shape)} vs {tb.dtype}{tuple(tb.shape)}")
        if (
            ta.contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()
            != tb.contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()
        ):
            raise AssertionError(f"{where}: tensor values differ")
    elif isinstance(a, dict) and isinstance(b, dict):
        if list(a) != list(b):
            raise AssertionError(f"{where}: keys {sorted(map(str, a))[:8]} vs {sorted(map(str, b))[:8]}")
        for k in a:
            _same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            raise AssertionError(f"{where}: length {len(a)} vs {len(b)}")
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{where}[{i}]")
    elif type(a) is not type(b) or a != b:
        if not (isinstance(a, float) and isinstance(b, float) and a != a and b != b):
            raise AssertionError(f"{where}: {a!r} vs {b!r}")


def upgrade(src: Path, dest: Path) -> dict:
    """Rewrite ``src`` as ``dest`` in the current format; returns ``{"before": bytes, "after": bytes}``."""
    from oaaformer.io.checkpoint import load_checkpoint, write_checkpoint
    from oaaformer.io.rng_state import plain_rng_state

    before = src.stat().st_size
    ckpt = load_checkpoint(src, map_location="cpu")
    extra = dict(ckpt.get("extra") or {})
    if extra.get("rng") is not None:
        extra["rng"] = plain_rng_state(extra["rng"])
    ckpt["extra"] = extra
    write_checkpoint(dest, ckpt)
    again = load_checkpoint(dest, map_location="cpu")
    for key in ckpt:
        if key not in ("format_version", "content_sha256"):
            _same(ckpt[key], again[key], key)
    return {"before": before, "after": dest.stat().st_size}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", type=Path)
    p.add_argument("dest", type=Path, nargs="?", help="default: rewrite the source in place")
    a = p.parse_args()
    if not a.source.is_file():
        sys.exit(f"upgrade_checkpoint: source {str(a.source)!r} does not exist")
    sizes = upgrade(a.source, a.dest or a.source)
    print(f"wrote {a.dest or a.source} ({sizes['before']} -> {sizes['after']} bytes)")


if __name__ == "__main__":
    main()

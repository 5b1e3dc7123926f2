#!/usr/bin/env python3
"""``oaaformer export-weights`` run from a checkout: a training checkpoint as compact fp16 inference
weights, optionally split into parts (``--split-mb``) and joined again (``--join``).

    python tools/export_weights.py runs/objects/last.pth oaaformer/weights/objects.pth
    python tools/export_weights.py runs/scenes/last.pth scenes.pth --set coarse_matching.tau=0.03

The logic lives in :mod:`oaaformer.io.export`; ``oaaformer export-weights --help`` lists the options.
"""

from __future__ import annotations

import sys

from oaaformer.cli import main

if __name__ == "__main__":
    sys.exit(main(["export-weights", *sys.argv[1:]]))

"""The sample data of the tools in tools/ (run as ``python tools/X.py``, so this folder is on
``sys.path``): where it lives and the real 3DMatch pairs in it."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


def data_root() -> Path:
    """``$OAAFORMER_DATA`` if set, else ``../shared/data`` next to the repository (may not exist)."""
    env = os.environ.get("OAAFORMER_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


def fragment(scene: str, index: int) -> Path:
    """A 3DMatch test fragment of the sample data: ``<data_root>/3dmatch/test/<scene>/cloud_bin_<index>.pth``."""
    return data_root() / "3dmatch" / "test" / scene / f"cloud_bin_{index}.pth"


def read_real_pair(folder: Path) -> dict:
    """A real pair folder (``gt.json`` + two fragments, .pth or .ply): ``src_points (N,3)`` and
    ``ref_points (M,3)`` float64 (source = ``gt["source"]``), ``transform (4,4)`` float64
    (``T_source_to_target``, verbatim), ``gt`` (the parsed json) and ``name``."""
    from oaaformer.io import read_points

    folder = Path(folder)
    gt = json.loads((folder / "gt.json").read_text())
    return {
        "src_points": np.asarray(read_points(folder / gt["source"]["file"]), np.float64),
        "ref_points": np.asarray(read_points(folder / gt["target"]["file"]), np.float64),
        "transform": np.asarray(gt["T_source_to_target"], np.float64),
        "gt": gt,
        "name": folder.name,
    }


def real_pairs(root: Path | None = None, names=None):
    """Yield :func:`read_real_pair` of every pair folder (one holding ``gt.json``) under
    ``<root>/3dmatch/pairs`` (``root`` defaults to :func:`data_root`), sorted by name; only the
    folders in ``names`` if given. Nothing when the folder is absent."""
    pairs = Path(root if root is not None else data_root()) / "3dmatch" / "pairs"
    if not pairs.is_dir():
        return
    for d in sorted(pairs.iterdir()):
        if (d / "gt.json").is_file() and (not names or d.name in names):
            yield read_real_pair(d)

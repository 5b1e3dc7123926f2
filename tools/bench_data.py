"""Data-pipeline throughput: pairs per second through the DataLoader (collate = the input
preparation) for 3DMatch-size inputs, on the real sample fragments with the 3dmatch config.

The real fragments (redkitchen 0/5 and 21/34 from ``../shared/data``) are symlinked into a
temporary GeoTransformer-layout tree, read by :class:`oaaformer.data.ThreeDMatch` (test split: no
augmentation, as in evaluation; ``--train`` adds the training augmentation) and
collated one pair per batch.

    python tools/bench_data.py [--workers 2] [--pairs 60] [--limits 38,36,36,38] [--train]
"""

from __future__ import annotations

import argparse
import os
import pickle
import platform
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from oaaformer.config import load_config
from oaaformer.data import ThreeDMatch, build_dataloader, collate

from sample_data import data_root

PAIRS = {"regtr_redkitchen_0_5": (0, 5), "predator_demo_redkitchen_21_34": (21, 34)}
SCENE = "7-scenes-redkitchen"


def shared_data() -> Path:
    root = data_root()
    if not root.is_dir():
        sys.exit(f"bench_data: real sample data not found at {root} (set OAAFORMER_DATA)")
    return root


def build_tree(shared: Path, root: Path) -> None:
    """GeoTr layout: data/{test,train}/<scene>/cloud_bin_*.pth, metadata/benchmarks, metadata/train.pkl."""
    for split in ("test", "train"):
        d = root / "data" / split / SCENE
        d.mkdir(parents=True)
        for name in PAIRS:
            for f in (shared / "3dmatch/pairs" / name).glob("*.pth"):
                (d / f.name).symlink_to(f)
    (root / "metadata/benchmarks").mkdir(parents=True)
    for bm in ("3DMatch", "3DLoMatch"):
        (root / "metadata/benchmarks" / bm).symlink_to(shared / "3dmatch/benchmarks" / bm)
    import json

    recs = []
    for name, (i, j) in PAIRS.items():
        T = np.asarray(json.loads((shared / "3dmatch/pairs" / name / "gt.json").read_text())["T_source_to_target"])
        recs.append(
            dict(
                scene_name=SCENE,
                frag_id0=i,
                frag_id1=j,
                pcd0=f"train/{SCENE}/cloud_bin_{i}.pth",
                pcd1=f"train/{SCENE}/cloud_bin_{j}.pth",
                rotation=T[:3, :3],
                translation=T[:3, 3],
                overlap=0.5,
            )
        )
    (root / "metadata/train.pkl").write_bytes(pickle.dumps(recs))


class Repeat(torch.utils.data.Dataset):
    def __init__(self, base, indices, n):
        self.base, self.indices, self.n = base, indices, n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return self.base[self.indices[i % len(self.indices)]]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--pairs", type=int, default=60)
    ap.add_argument("--limits", default="38,36,36,38", help="neighbour limits, or 'none' (histogram bound 180)")
    ap.add_argument("--train", action="store_true", help="train split with the training augmentation")
    args = ap.parse_args(argv)
    limits = None if args.limits == "none" else [int(x) for x in args.limits.split(",")]
    over = [] if limits is None else [f"backbone.neighbor_limits=[{','.join(map(str, limits))}]"]
    cfg = load_config("3dmatch", *over)
    warnings.filterwarnings("ignore", message="ThreeDMatch: .*Sigma_00 = 0")  # Predator copy of gt.info
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "3DMatch"
        build_tree(shared_data(), root)
        if args.train:
            base = ThreeDMatch(root, split="train")
            idx = [0, 1]
        else:
            base = ThreeDMatch(root, split="test")
            idx = [base.index_of(SCENE, 0, 5), ThreeDMatch(root, "test", "3DLoMatch").index_of(SCENE, 21, 34)]
            lo = ThreeDMatch(root, split="test", benchmark="3DLoMatch")
            base.pairs = base.pairs + [lo.pairs[idx[1]]]
            idx[1] = len(base.pairs) - 1
        ds = Repeat(base, idx, args.pairs)
        # single process: item read and collate separately
        t0 = time.perf_counter()
        items = [ds[i] for i in range(10)]
        t_read = (time.perf_counter() - t0) / 10
        from oaaformer.ops import set_num_threads

        set_num_threads(1)  # as inside a DataLoader worker (worker_init_fn)
        torch.set_num_threads(1)
        t0, c0 = time.perf_counter(), time.process_time()
        for it in items:
            b = collate([it], cfg)
        t_coll, c_coll = (time.perf_counter() - t0) / 10, (time.process_time() - c0) / 10
        n0 = [int(x) for x in b["lengths"][0]]
        nl = [int(x.sum()) for x in b["lengths"]]
        widths = [int(x.shape[1]) for x in b["neighbors"]]
        loader = build_dataloader(ds, cfg, batch_size=1, num_workers=args.workers)
        it = iter(loader)
        next(it)  # worker start-up excluded
        t0 = time.perf_counter()
        n = 1
        for _ in it:
            n += 1
        dt = time.perf_counter() - t0
        rate = (n - 1) / dt
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}")
    print(
        f"split={'train (augmented)' if args.train else 'test'} limits={limits or 'histogram bound'} "
        f"points/pair(last)={n0} level sizes={nl} neighbour widths={widths}"
    )
    print(f"load average {os.getloadavg()[0]:.1f}")
    print(
        f"single process, 1 thread: read {t_read * 1e3:.1f} ms/pair, collate {t_coll * 1e3:.1f} ms/pair wall "
        f"({c_coll * 1e3:.1f} ms CPU) -> {1 / (t_read + t_coll):.1f} pairs/s"
    )
    print(f"DataLoader workers={args.workers}: {rate:.1f} pairs/s over {n - 1} pairs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

#!/usr/bin/env python3
"""How much local geometry a scene pair offers, synthetic rooms beside the real 3DMatch pairs.

Two numbers per pair, averaged per data source (no model involved):

- ``planar``: fraction of points (2.5 cm grid) whose 10 cm neighbourhood is a plane (smallest
  covariance eigenvalue < 0.5 % of the sum). Real fragments' sensor noise inflates the smallest
  eigenvalue, so real values are a lower bound of their true planarity.
- ``fpfh_ir``: inlier ratio of mutual-nearest-neighbour FPFH matches (``fpfh_correspondences`` at
  2.5 cm, the FPFH baseline's setting) under the ground truth, threshold 10 cm (3DMatch's tau_1):
  how distinctive the geometry is for a hand-crafted descriptor.

    python tools/scene_realism.py --pairs 20                 # synthetic-scenes(-lo) + real pairs
    python tools/scene_realism.py --pairs 20 --source lo     # one source only
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from _common import real_pairs  # noqa: E402

VOXEL = 0.025
PLANE_RADIUS = 0.10
PLANE_RATIO = 0.005
INLIER_RADIUS = 0.10


def planar_fraction(points: np.ndarray) -> float:
    """Fraction of ``points (N, 3)`` (after 2.5 cm grid subsampling) with a planar 10 cm patch."""
    from oaaformer.data.synthetic_geometry import voxel_barycentres
    p = voxel_barycentres(points, VOXEL)
    tree = cKDTree(p)
    nbrs = tree.query_ball_point(p, PLANE_RADIUS, workers=-1)
    planar, counted = 0, 0
    for i, idx in enumerate(nbrs):
        if len(idx) < 6:
            continue
        q = p[idx] - p[idx].mean(axis=0)
        ev = np.linalg.eigvalsh(q.T @ q)
        counted += 1
        planar += ev[0] < PLANE_RATIO * ev.sum()
    return planar / max(counted, 1)


def fpfh_inlier_ratio(src: np.ndarray, ref: np.ndarray, transform: np.ndarray) -> float:
    from oaaformer.registration import fpfh_correspondences
    s, r = fpfh_correspondences(src, ref, VOXEL)[:2]
    if len(s) == 0:
        return 0.0
    moved = s @ transform[:3, :3].T + transform[:3, 3]
    return float(np.mean(np.linalg.norm(moved - r, axis=1) < INLIER_RADIUS))


def synthetic_pairs(name: str, n: int):
    from oaaformer.data.synthetic import benchmark_dataset
    ds = benchmark_dataset(name)
    for i in range(min(n, len(ds))):
        item = ds[i]
        yield (f"{name}/{i}", item["src_points"].astype(np.float64), item["ref_points"].astype(np.float64),
               item["transform"], float(item["overlap"]))


def real_rows():
    for p in real_pairs():
        yield (p["name"], p["src_points"], p["ref_points"], p["transform"], float(p["gt"]["overlap"]["gt_overlap_log"]))


def measure(rows) -> dict:
    out = []
    for name, src, ref, T, ov in rows:
        t0 = time.perf_counter()
        out.append({"pair": name, "overlap": ov, "points": (len(src) + len(ref)) // 2,
                    "planar": 0.5 * (planar_fraction(src) + planar_fraction(ref)),
                    "fpfh_ir": fpfh_inlier_ratio(src, ref, T), "seconds": time.perf_counter() - t0})
    return {"pairs": len(out), "rows": out,
            **{k: float(np.mean([r[k] for r in out])) if out else float("nan")
               for k in ("overlap", "points", "planar", "fpfh_ir")}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=20, help="synthetic pairs per benchmark (first N)")
    ap.add_argument("--source", choices=("all", "normal", "lo", "real"), default="all")
    ap.add_argument("--json", type=Path, help="also write the per-pair rows here")
    args = ap.parse_args(argv)
    if args.pairs < 1:
        ap.error(f"--pairs expected a positive int, got {args.pairs}")
    sources = {"normal": lambda: synthetic_pairs("synthetic-scenes", args.pairs),
               "lo": lambda: synthetic_pairs("synthetic-scenes-lo", args.pairs),
               "real": real_rows}
    chosen = list(sources) if args.source == "all" else [args.source]
    results = {}
    print("| source | pairs | mean overlap | mean points | planar (10 cm) | FPFH IR (10 cm) |")
    print("|---|---|---|---|---|---|")
    for key in chosen:
        res = measure(sources[key]())
        results[key] = res
        print(f"| {key} | {res['pairs']} | {res['overlap']:.2f} | {res['points']:.0f} | "
              f"{100 * res['planar']:.1f} % | {100 * res['fpfh_ir']:.1f} % |", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark of the C++ neighbourhood ops against Open3D and scipy.

One run, side by side on the same inputs; prints a markdown table of medians and the speed-up
ratios against each baseline. Not a test: nothing asserts here.

Inputs: a real 3DMatch fragment (already on a 2.5 cm grid) and a synthetic 1,000,000-point
indoor-like scene (points on box surfaces, 8 x 8 x 3 m, 2 mm noise). The neighbour searches use
the scene subsampled at 0.025 (with our grid_subsample); each cloud is queried against itself.

Timings include everything each library needs from points to result: our ops include input
validation and the kd-tree builds; scipy includes cKDTree construction; open3d.core includes
NearestNeighborSearch construction and the index build. Open3D's voxel_down_sample is timed on a
prebuilt legacy PointCloud (the Vector3dVector conversion is excluded, in its favour).

    python tools/bench_ops.py [--fragment PATH] [--repeats 7] [--threads N] [--only fragment]
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
from pathlib import Path

import numpy as np

from oaaformer import ops
from oaaformer.bench import interleaved_medians, synthetic_scene  # also the core of `oaaformer bench`
from oaaformer.io import read_points

_DEFAULT_FRAGMENT = (
    Path(__file__).resolve().parents[1].parent
    / "shared"
    / "data"
    / "3dmatch"
    / "pairs"
    / "regtr_redkitchen_0_5"
    / "cloud_bin_0.pth"
)
RADIUS, MAX_NEIGHBORS, K, VOXEL = 0.0625, 40, 16, 0.025


def bench_input(name: str, raw: np.ndarray, repeats: int) -> list[tuple[str, str, float]]:
    import open3d as o3d
    import open3d.core as o3c
    from scipy.spatial import cKDTree

    rows = []
    raw32 = np.ascontiguousarray(raw, dtype=np.float32)
    n_raw = np.array([len(raw32)], np.int64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(raw32.astype(np.float64)))
    label = f"grid_subsample (v={VOXEL})"
    for impl, ms in interleaved_medians(
        [
            ("ours", lambda: ops.grid_subsample(raw32, n_raw, VOXEL)),
            ("open3d voxel_down_sample", lambda: pcd.voxel_down_sample(VOXEL)),
        ],
        repeats,
    ):
        rows.append((label, impl, ms))

    # Neighbour searches on the 2.5 cm cloud (the fragment is already on that grid).
    pts = raw32 if name.startswith("3DMatch") else ops.grid_subsample(raw32, n_raw, VOXEL)[0]
    lens = np.array([len(pts)], np.int64)
    pts_t = o3c.Tensor.from_numpy(pts)

    def scipy_radius():
        return cKDTree(pts).query(pts, k=MAX_NEIGHBORS, distance_upper_bound=RADIUS, workers=-1)

    def o3d_radius():
        nns = o3c.nns.NearestNeighborSearch(pts_t)
        nns.hybrid_index(RADIUS)
        return nns.hybrid_search(pts_t, RADIUS, MAX_NEIGHBORS)

    def scipy_knn():
        return cKDTree(pts).query(pts, k=K, workers=-1)

    def o3d_knn():
        nns = o3c.nns.NearestNeighborSearch(pts_t)
        nns.knn_index()
        return nns.knn_search(pts_t, K)

    label = f"radius (r={RADIUS}, max {MAX_NEIGHBORS})"
    for impl, ms in interleaved_medians(
        [
            ("ours", lambda: ops.radius_neighbors(pts, pts, lens, lens, RADIUS, MAX_NEIGHBORS)),
            ("scipy cKDTree.query", scipy_radius),
            ("open3d.core hybrid_search", o3d_radius),
        ],
        repeats,
    ):
        rows.append((label, impl, ms))
    label = f"knn (k={K})"
    for impl, ms in interleaved_medians(
        [
            ("ours", lambda: ops.knn(pts, pts, K)),
            ("scipy cKDTree.query", scipy_knn),
            ("open3d.core knn_search", o3d_knn),
        ],
        repeats,
    ):
        rows.append((label, impl, ms))
    return rows, len(raw32), len(pts)


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except Exception:
        pass
    return platform.processor() or "unknown"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fragment", type=Path, default=_DEFAULT_FRAGMENT)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=None, help="ops.set_num_threads (default: all)")
    ap.add_argument("--only", choices=["fragment", "synthetic"], default=None, help="run one input only (quick checks)")
    args = ap.parse_args()
    if args.threads:
        ops.set_num_threads(args.threads)

    inputs = []
    if args.only == "synthetic":
        pass
    elif args.fragment.exists():
        frag = read_points(args.fragment)  # (N, 3) float64; .pth through the restricted unpickler
        inputs.append(("3DMatch fragment", frag))
    else:
        print(f"fragment not found: {args.fragment} (skipping it)")
    if args.only != "fragment":
        inputs.append(("synthetic 1M", synthetic_scene()))

    results, sizes = {}, {}
    for name, raw in inputs:
        rows, n_raw, n_sub = bench_input(name, raw, args.repeats)
        sizes[name] = (n_raw, n_sub)
        for op, impl, ms in rows:
            results[(op, impl, name)] = ms

    names = [n for n, _ in inputs]
    print(
        f"machine: {os.cpu_count()} CPUs ({cpu_model()}); ours: {ops.get_num_threads()} threads;"
        f" median of {args.repeats} interleaved rounds; load average before: {os.getloadavg()[0]:.1f}"
    )
    for n in names:
        print(f"  {n}: {sizes[n][0]} points raw, {sizes[n][1]} after the 0.025 grid")
    head = (
        "| op | implementation | "
        + " | ".join(f"{n} (ms)" for n in names)
        + " | "
        + " | ".join(f"ours speed-up, {n}" for n in names)
        + " |"
    )
    print(head)
    print("|" + "---|" * (2 + 2 * len(names)))
    ops_order = list(dict.fromkeys(op for op, _, _ in results))
    for op in ops_order:
        impls = list(dict.fromkeys(i for o, i, _ in results if o == op))
        for impl in impls:
            ms = [results[(op, impl, n)] for n in names]
            ratio = [
                "" if impl == "ours" else f"{results[(op, impl, n)] / results[(op, 'ours', n)]:.2f}x" for n in names
            ]
            print(f"| {op} | {impl} | " + " | ".join(f"{m:.1f}" for m in ms) + " | " + " | ".join(ratio) + " |")


if __name__ == "__main__":
    main()

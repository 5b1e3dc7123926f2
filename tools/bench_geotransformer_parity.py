"""CPU forward time: our all-modules-off model (GeoTransformer) vs the official GeoTransformer code.

Both models run in one process on the same real 3DMatch pair (the official input preparation,
float32, eval mode, no gradient), the official one with random weights and ours with those
weights mapped by name (oaaformer.io.geotransformer_weights), at the same thread count. The
forward includes the pose (LGR in both). The official code is imported from a local checkout as
the parity tests do (tools/geotransformer_reference.py: its CPU extension is compiled once into
--build-dir).

    python tools/bench_geotransformer_parity.py --threads 2 --repeats 3
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tools"))
import geotransformer_reference as g  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--reference",
        type=Path,
        default=REPO.parent / "shared" / "reference" / "geotransformer",
        help="official GeoTransformer checkout (default ../shared/reference/geotransformer)",
    )
    p.add_argument(
        "--pair",
        type=Path,
        default=REPO.parent / "shared" / "data" / "3dmatch" / "pairs" / "regtr_redkitchen_0_5",
        help="a pair folder with cloud_bin_<i>.pth (reference) and cloud_bin_<j>.pth (source) and gt.json",
    )
    p.add_argument("--ref", default="cloud_bin_0.pth", help="reference fragment in --pair")
    p.add_argument("--src", default="cloud_bin_5.pth", help="source fragment in --pair")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads for both models (default 2)")
    p.add_argument("--repeats", type=int, default=3, help="timed forwards per model after one warm-up (default 3)")
    p.add_argument(
        "--neighbor-limits",
        type=int,
        nargs=4,
        default=[38, 36, 36, 38],
        help="neighbour limits per level, the same for both (default 38 36 36 38)",
    )
    p.add_argument(
        "--build-dir",
        type=Path,
        default=g.default_build_dir(),
        help="where the official CPU extension is compiled (once; default $OAAFORMER_GEOTR_BUILD, "
        "else ~/.cache/oaaformer/geotransformer-ext)",
    )
    p.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    import oaaformer
    from oaaformer.io.geotransformer_weights import convert_state_dict

    torch.set_num_threads(args.threads)
    g.import_reference(args.reference, args.build_dir)
    exp = g.Experiment(args.reference, "3dmatch")
    theirs = exp.build_model(seed=0).eval()
    state, cfg = convert_state_dict(theirs.state_dict())
    cfg = dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, neighbor_limits=args.neighbor_limits))
    ours = oaaformer.build_model(cfg)
    ours.load_state_dict(state)
    ours.eval()

    ref = torch.load(args.pair / args.ref, weights_only=False).astype(np.float32)
    src = torch.load(args.pair / args.src, weights_only=False).astype(np.float32)
    T = np.asarray(json.loads((args.pair / "gt.json").read_text())["T_source_to_target"], np.float32)
    data = g.precompute(
        torch.from_numpy(np.concatenate([ref, src])), torch.tensor([len(ref), len(src)]), exp.cfg, args.neighbor_limits
    )
    data.update(features=torch.ones(len(ref) + len(src), 1), transform=torch.from_numpy(T), batch_size=1)
    batch = {k: data[k] for k in ("points", "lengths", "neighbors", "subsampling", "upsampling", "features")}
    batch.update(batch_size=1)

    def run_theirs():
        with g.cpu_only():
            return theirs(data)["estimated_transform"]

    def run_ours():
        return ours(batch)["transform"]

    times = {}
    with torch.no_grad():
        for name, fn in (("official", run_theirs), ("ours_all_off", run_ours)):
            fn()  # warm-up
            ts = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                fn()
                ts.append(time.perf_counter() - t0)
            times[name] = ts
        diff = float((run_ours().double() - run_theirs().double()).abs().max())
    res = {
        "pair": str(args.pair),
        "points": [len(ref), len(src)],
        "threads": args.threads,
        "superpoints": [int(x) for x in data["lengths"][-1]],
        "median_s": {k: statistics.median(v) for k, v in times.items()},
        "times_s": times,
        "transform_max_abs_diff": diff,
        "torch": torch.__version__,
    }
    print(
        f"pair {args.pair.name}: {len(ref)} / {len(src)} points, {args.threads} threads, "
        f"{args.repeats} timed forwards each (after one warm-up)"
    )
    for k, v in times.items():
        print(f"  {k:14s} median {statistics.median(v):7.2f} s   ({', '.join(f'{t:.2f}' for t in v)})")
    print(
        f"  speed-up {res['median_s']['official'] / res['median_s']['ours_all_off']:.2f}x; "
        f"transforms differ by {diff:.2e} (max abs)"
    )
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

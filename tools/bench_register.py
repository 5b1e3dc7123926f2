#!/usr/bin/env python
"""End-to-end timing of ``oaaformer register`` on a real 3DMatch pair, on the CPU or a GPU, next to
the official GeoTransformer forward on the same pair, device and run.

Rows (median of ``--repeats`` runs after one warm-up each, ``--threads`` torch threads; the rows
take turns run by run, so that a change of a shared machine's load hits every row alike; on a GPU
every stage is timed after a CUDA synchronisation):

* ``oaaformer`` - what ``oaaformer register SRC REF`` does after its imports: read both files
  (``oaaformer.io.read_points``), prepare (centre, grid subsample, cap, neighbour pyramid:
  ``preprocess`` + ``collate``), network (``backbone``, ``coarse``: structure embedding,
  transformer, overlap head, coarse matching; ``fine``: regions, LTM, Sinkhorn, hard matching) and
  ``pose`` (estimator + diagnostics: the support-margin re-solve and the overlap check). The model
  is loaded once through the public API (``oaaformer.load_model``), as a long-lived caller would;
  ``--exact`` adds a row with the exact structure embedding (``cfg.coarse.embedding_table='off'``;
  on a GPU the default already is the exact embedding).
* ``oaaformer CLI`` (``--cli``) - the console script as a subprocess (interpreter start, imports,
  model load included): wall time of the whole process.
* ``GeoTransformer (official)`` - the reference checkout's 3DMatch model
  (``experiments/geotransformer.3dmatch.stage4.gse.k3.max.oacl.stage2.sinkhorn``: its config and
  ``create_model``, random weights), its extension compiled on the fly (CPU sources,
  ``torch.utils.cpp_extension.load``, cached), its data preparation
  (``registration_collate_fn_stack_mode`` with its 3DMatch demo neighbour limits) and its forward
  (backbone, transformer, coarse matching, Sinkhorn, fine matching + LGR pose). Read = ``torch.load``
  of the two fragments.

``--profile N`` then runs N more ``oaaformer`` registrations under ``torch.profiler`` and prints
the kernel launches per registration, the fraction of the wall time the GPU was busy, and the
ops with the most device and host time: what to change next.

``--large N`` adds peak memory (VmHWM, fresh process per row) for an N-points-per-cloud case:
copies of the pair tiled 30 m apart until each cloud holds N points after the model's 2.5 cm grid
(``max_points=N``). The official model is skipped there unless ``--large-official`` (its dense
``(n, n, k, d)`` embedding needs tens of GB at that size).

    python tools/bench_register.py                      # CPU, redkitchen 5 -> 0, 2 threads, 5 runs
    python tools/bench_register.py --scene sun3d-home_md-home_md_scan9_2012_sep_30 --src 3 --ref 0
    python tools/bench_register.py --repeats 9 --cli --exact --large 100000
    python tools/bench_register.py --device cuda --threads 8 --repeats 20 --profile 5

Not a test; prints a markdown table (and ``--json`` a JSON line). The machine's load average is
printed with the table: timings on a shared machine are noisy.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
from measure import cpu_name, cuda_sync  # noqa: E402
from sample_data import fragment  # noqa: E402

REFERENCE = Path(os.environ.get("GEOTRANSFORMER_REFERENCE", REPO.parent / "shared" / "reference" / "geotransformer"))
GEOTR_LIMITS = [38, 36, 36, 38]  # GeoTransformer's 3DMatch demo neighbour limits
STAGES = ("read", "prepare", "backbone", "coarse", "fine", "pose")


def vm_kib(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    return 0


# ----------------------------------------------------------------------------------- oaaformer
def ours_runner(src: Path, ref: Path, model, table: str = "inference", **kw):
    """One timed ``register`` (read included) with the structure embedding in ``table`` mode."""
    from oaaformer import api
    from oaaformer.io import read_points

    def once() -> dict:
        model.transformer.embedding.table = table
        model.profile_stages = True
        model.stage_stats = {}
        t0 = time.perf_counter()
        s, t = read_points(src), read_points(ref)
        t_read = time.perf_counter() - t0
        res = api.register(s, t, model=model, **kw)
        total = time.perf_counter() - t0
        st = {k: v["time_s"] for k, v in model.stage_stats.items()}
        tm = res.timings
        model.profile_stages = False
        model.transformer.embedding.table = "inference"
        return {
            "read": t_read,
            "prepare": tm["preprocess"] + tm["collate"],
            "backbone": st.get("backbone", 0.0),
            "coarse": st.get("coarse", 0.0),
            "fine": st.get("fine", 0.0),
            "pose": tm["pose"] + tm.get("diagnostics", 0.0),
            "network": tm["network"],
            "total": total,
            "correspondences": len(res.corr_scores),
        }

    return once


def medians(runs) -> dict:
    return {k: (int if k == "correspondences" else float)(statistics.median(r[k] for r in runs)) for k in runs[0]}


def interleaved(runners: dict, repeats: int) -> dict:
    """One warm-up each, then ``repeats`` rounds that run every row once (round-robin, so that a
    change of the machine's load hits every row alike); medians per row."""
    runs = {name: [] for name in runners}
    for r in range(repeats + 1):
        for name, once in runners.items():
            row = once()
            if r:
                runs[name].append(row)
    return {name: medians(v) for name, v in runs.items()}


def cli_runner(src: Path, ref: Path, threads: int, device: str = "cpu"):
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), OAAFORMER_NUM_THREADS=str(threads))

    def once() -> dict:
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "oaaformer.cli", "register", str(src), str(ref), "--device", device],
            check=True,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        return {"total": time.perf_counter() - t0}

    return once


# ------------------------------------------------------------------------------------ official
def load_official(build_dir: Path, device):
    from geotransformer_reference import Experiment, cpu_only, import_reference  # the tests' oracle loader

    import_reference(REFERENCE, build_dir)
    exp = Experiment(REFERENCE, "3dmatch")
    model = exp.build_model(seed=0).eval().to(device)
    # on the CPU its unconditional .cuda() calls must return the tensor itself
    return exp, model, cpu_only if device.type == "cpu" else contextlib.nullcontext


def official_runner(src: Path | None, ref: Path | None, build_dir: Path, points=None, device=None):
    import torch

    device = torch.device("cpu") if device is None else device
    exp, model, device_context = load_official(build_dir, device)
    from geotransformer.utils.data import registration_collate_fn_stack_mode

    cfg = exp.cfg
    spans = {}

    def timed(name, module):
        # synchronised on a GPU, as oaaformer's stage timings are
        def pre(*_):
            cuda_sync(device)
            spans[name + "_t0"] = time.perf_counter()

        def post(*_):
            cuda_sync(device)
            spans[name] = spans.get(name, 0.0) + time.perf_counter() - spans.pop(name + "_t0")

        module.register_forward_pre_hook(pre)
        module.register_forward_hook(post)

    timed("backbone", model.backbone)
    timed("transformer", model.transformer)

    def once() -> dict:
        spans.clear()
        t0 = time.perf_counter()
        if points is None:
            src_pts = torch.load(src, weights_only=False).astype(np.float32)
            ref_pts = torch.load(ref, weights_only=False).astype(np.float32)
        else:
            src_pts, ref_pts = points
        t_read = time.perf_counter() - t0
        t1 = time.perf_counter()
        data = {
            "ref_points": ref_pts,
            "src_points": src_pts,
            "ref_feats": np.ones((len(ref_pts), 1), np.float32),
            "src_feats": np.ones((len(src_pts), 1), np.float32),
            "transform": np.eye(4, dtype=np.float32),
        }
        batch = registration_collate_fn_stack_mode(
            [data], cfg.backbone.num_stages, cfg.backbone.init_voxel_size, cfg.backbone.init_radius, GEOTR_LIMITS
        )
        batch["transform"] = torch.from_numpy(data["transform"])

        # its neighbour tables are column slices; its trainer's to_cuda copies make them
        # contiguous (its index_select uses .view): the same copy here, with the move to the device
        def moved(v):
            if isinstance(v, list):
                return [t.to(device).contiguous() for t in v]
            return v.to(device) if isinstance(v, torch.Tensor) else v

        batch = {k: moved(v) for k, v in batch.items()}
        cuda_sync(device)
        t_prep = time.perf_counter() - t1
        t2 = time.perf_counter()
        with torch.no_grad(), device_context():
            out = model(batch)
            cuda_sync(device)
        t_net = time.perf_counter() - t2
        total = time.perf_counter() - t0
        bb, tr = spans.get("backbone", 0.0), spans.get("transformer", 0.0)
        # coarse = the transformer; the rest of the forward is coarse matching and the fine level
        # with its LGR pose (one call in the official model)
        return {
            "read": t_read,
            "prepare": t_prep,
            "backbone": bb,
            "coarse": tr,
            "fine": t_net - bb - tr,
            "pose": float("nan"),
            "network": t_net,
            "total": total,
            "correspondences": int(out["src_corr_points"].shape[0]),
        }

    return once


# --------------------------------------------------------------------------------- large case
def tiled_pair(scene: str, src: int, ref: int, target: int, voxel: float = 0.025):
    """Copies of the pair 30 m apart (x) until each cloud holds ``target`` points after the grid."""
    import torch

    from oaaformer.ops import grid_subsample

    s = torch.load(fragment(scene, src), weights_only=False)
    r = torch.load(fragment(scene, ref), weights_only=False)
    n = len(grid_subsample(np.asarray(s, np.float32), np.array([len(s)]), voxel).points)
    copies = int(np.ceil(target / max(n, 1)))
    shift = np.zeros(3)
    out_s, out_r = [], []
    for c in range(copies):
        shift[0] = 30.0 * c
        out_s.append(s + shift)
        out_r.append(r + shift)
    return np.concatenate(out_s).astype(np.float32), np.concatenate(out_r).astype(np.float32)


def child_large(args) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    src, ref = tiled_pair(args.scene, args.src, args.ref, args.large)
    if args.child == "official":
        base = vm_kib("VmRSS")
        row = official_runner(None, None, Path(args.build_dir), points=(src, ref))()
    else:
        import oaaformer

        model = oaaformer.load_model(args.weights, device="cpu")
        if args.child == "exact":
            model.transformer.embedding.table = "off"
        base = vm_kib("VmRSS")
        from oaaformer import api

        model.profile_stages = True
        model.stage_stats = {}
        t0 = time.perf_counter()
        res = api.register(src, ref, model=model, device="cpu", max_points=args.large)
        row = {"total": time.perf_counter() - t0, "points": [len(res.src_points), len(res.ref_points)]}
    row.update(peak_mib=vm_kib("VmHWM") / 1024, above_start_mib=(vm_kib("VmHWM") - base) / 1024)
    return row


def large_rows(args) -> dict:
    rows = {}
    kinds = ["ours"] + (["exact"] if args.exact else []) + (["official"] if args.large_official else [])
    for kind in kinds:
        cmd = [
            sys.executable,
            __file__,
            "--child",
            kind,
            "--large",
            str(args.large),
            "--threads",
            str(args.threads),
            "--scene",
            args.scene,
            "--src",
            str(args.src),
            "--ref",
            str(args.ref),
            "--build-dir",
            args.build_dir,
        ]
        if args.weights:
            cmd += ["--weights", args.weights]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            rows[kind] = {
                "error": out.stderr.strip().splitlines()[-1] if out.stderr.strip() else f"rc {out.returncode}"
            }
        else:
            rows[kind] = json.loads(out.stdout.strip().splitlines()[-1])
    return rows


# ------------------------------------------------------------------------------------ profile
def profile_rows(once, runs: int, device, top: int = 20) -> None:
    """``runs`` calls of ``once`` under torch.profiler: launches, GPU busy fraction, top ops."""
    from torch.autograd import DeviceType
    from torch.profiler import ProfilerActivity, profile

    cuda = device.type == "cuda"
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with profile(activities=activities) as prof:
        t0 = time.perf_counter()
        for _ in range(runs):
            once()
        cuda_sync(device)
        wall = time.perf_counter() - t0
    events = prof.key_averages()

    def device_us(e):
        return getattr(e, "self_device_time_total", getattr(e, "self_cuda_time_total", 0.0))

    busy = sum(device_us(e) for e in events if e.device_type == DeviceType.CUDA) / 1e6
    launches = sum(e.count for e in events if e.key in ("cudaLaunchKernel", "cudaLaunchKernelExC", "cuLaunchKernel"))
    aten = sum(e.count for e in events if e.key.startswith("aten::"))
    print(f"\nProfile of {runs} oaaformer registrations: {wall / runs * 1e3:.1f} ms each (profiler on)")
    print(f"- aten ops per registration (nested calls included): {aten / runs:.0f}")
    if cuda:
        print(f"- kernel launches per registration: {launches / runs:.0f}")
        print(f"- GPU busy: {busy / wall:.0%} of the wall time ({busy / runs * 1e3:.1f} ms per registration)")
        print("\n" + events.table(sort_by="self_cuda_time_total", row_limit=top, max_name_column_width=60))
    print("\n" + events.table(sort_by="self_cpu_time_total", row_limit=top, max_name_column_width=60))


# ----------------------------------------------------------------------------------------- main
def fmt(x, scale: float = 1.0) -> str:
    return "-" if x is None or (isinstance(x, float) and np.isnan(x)) else f"{x * scale:.2f}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__
    )
    p.add_argument("--scene", default="7-scenes-redkitchen", help="3DMatch test scene under shared/data/3dmatch/test")
    p.add_argument("--src", type=int, default=5, help="source fragment index (default 5)")
    p.add_argument("--ref", type=int, default=0, help="reference fragment index (default 0)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    p.add_argument("--threads", type=int, default=2, help="torch (and C++ op) threads (default 2)")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per row after one warm-up (default 5)")
    p.add_argument("--weights", default=None, help="oaaformer weights (default: register's default, 'indoor')")
    p.add_argument("--exact", action="store_true", help="add a row with the exact structure embedding")
    p.add_argument("--cli", action="store_true", help="add the console script as a subprocess (startup included)")
    p.add_argument("--no-official", action="store_true", help="skip the official GeoTransformer row")
    p.add_argument("--large", type=int, default=0, metavar="N", help="peak memory for N points per cloud (0: skip)")
    p.add_argument("--large-official", action="store_true", help="also run the official model on the large case")
    p.add_argument(
        "--build-dir",
        default=str(Path.home() / ".cache" / "oaaformer" / "geotransformer-ext"),
        help="cache folder of the official extension build",
    )
    p.add_argument("--profile", type=int, default=0, metavar="N", help="profile N more oaaformer runs (0: skip)")
    p.add_argument("--json", action="store_true", help="also print the results as one JSON line")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    os.environ.setdefault("OAAFORMER_NUM_THREADS", str(args.threads))
    if args.child:
        print(json.dumps(child_large(args)))
        return 0

    import torch

    import oaaformer
    from oaaformer.device import resolve_device

    device = resolve_device(args.device, "bench_register", SystemExit, flag="--device")
    if args.large and device.type != "cpu":
        p.error("--large measures host memory: use it with --device cpu (GPUs: tools/bench_model.py --sections large)")
    torch.set_num_threads(args.threads)
    src, ref = fragment(args.scene, args.src), fragment(args.scene, args.ref)
    for f in (src, ref):
        if not f.is_file():
            p.error(f"no fragment {f}")
    load0 = os.getloadavg()[0]
    model = oaaformer.load_model(args.weights, device=device)
    runners = {"oaaformer": ours_runner(src, ref, model, device=str(device))}
    if args.exact:
        runners["oaaformer, exact embedding"] = ours_runner(src, ref, model, table="off", device=str(device))
    if args.cli:
        runners["oaaformer CLI (process)"] = cli_runner(src, ref, args.threads, str(device))
    if not args.no_official:
        runners["GeoTransformer (official)"] = official_runner(src, ref, Path(args.build_dir), device=device)
    rows = interleaved(runners, args.repeats)
    large = large_rows(args) if args.large else {}
    load1 = os.getloadavg()[0]

    where = f"GPU {torch.cuda.get_device_name(device)}" if device.type == "cuda" else f"CPU {cpu_name()}"
    unit, scale = ("ms", 1e3) if device.type == "cuda" else ("s", 1.0)
    print(
        f"\n{args.scene} cloud_bin_{args.src} -> cloud_bin_{args.ref}, {where}, {args.threads} threads, "
        f"torch {torch.__version__}, median of {args.repeats} (load average {load0:.1f} -> {load1:.1f})\n"
    )
    print("| row | " + " | ".join(STAGES) + f" | network | total ({unit}) | corr |")
    print("|---|" + "---:|" * (len(STAGES) + 3))
    for name, r in rows.items():
        print(
            f"| {name} | "
            + " | ".join(fmt(r.get(s), scale) for s in STAGES)
            + f" | {fmt(r.get('network'), scale)} | **{fmt(r['total'], scale)}** | {r.get('correspondences', '-')} |"
        )
    off = rows.get("GeoTransformer (official)")
    if off:
        print(
            f"\noaaformer total vs official total: {off['total'] / rows['oaaformer']['total']:.1f}x faster; "
            f"network vs official forward: {off['network'] / rows['oaaformer']['network']:.1f}x"
        )
    if large:
        print(f"\nPeak memory, {args.large} points per cloud (fresh process each, VmHWM):\n")
        print("| row | points after prep (src, ref) | time (s) | peak RSS (MiB) | above start (MiB) |")
        print("|---|---|---:|---:|---:|")
        for name, r in large.items():
            if "error" in r:
                print(f"| {name} | failed: {r['error']} | | | |")
            else:
                print(
                    f"| {name} | {r.get('points', '-')} | {fmt(r.get('total'))} | {r['peak_mib']:.0f} | "
                    f"{r['above_start_mib']:.0f} |"
                )
    if args.profile:
        profile_rows(runners["oaaformer"], args.profile, device)
    if args.json:
        print(json.dumps({"rows": rows, "large": large, "threads": args.threads, "load": [load0, load1]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark registry: CLI name -> config preset, metric protocol and dataset factory."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["BenchmarkSpec", "BENCHMARKS", "get_benchmark", "build_dataset"]


@dataclass(frozen=True)
class BenchmarkSpec:
    """One evaluation benchmark.

    ``protocol`` picks the table layout and the registration-recall definition:
    ``3dmatch`` (FMR / IR / RR by the gt.info protocol, per-scene means), ``kitti``
    (RTE cm / RRE / RR with RRE < 5° and RTE < 2 m), ``modelnet`` (RRE / RTE / CD),
    ``synthetic-objects`` (ModelNet layout plus FMR / IR / RR by the cfg.eval thresholds),
    ``synthetic-scenes`` (3DMatch layout and RR protocol, with the information matrix built from
    the GT overlap points, :func:`oaaformer.metrics.overlap_information_matrix`, since the
    synthetic fragments have no gt.info).
    """

    name: str
    config: str
    protocol: str
    title: str
    needs_data: bool
    overlap: str = "normal"  # normal | lo
    rotatable: bool = False  # --rotated allowed


BENCHMARKS: dict[str, BenchmarkSpec] = {
    s.name: s
    for s in [
        BenchmarkSpec("3dmatch", "3dmatch", "3dmatch", "3DMatch", True, "normal", True),
        BenchmarkSpec("3dlomatch", "3dmatch", "3dmatch", "3DLoMatch", True, "lo", True),
        BenchmarkSpec("kitti", "kitti", "kitti", "KITTI", True),
        BenchmarkSpec("modelnet", "modelnet", "modelnet", "ModelNet", True, "normal"),
        BenchmarkSpec("modellonet", "modelnet", "modelnet", "ModelLoNet", True, "lo"),
        BenchmarkSpec("synthetic", "synthetic", "synthetic-objects", "Synthetic", False, "normal"),
        BenchmarkSpec("synthetic-lo", "synthetic", "synthetic-objects", "Synthetic-Lo", False, "lo"),
        BenchmarkSpec("synthetic-scenes", "synthetic-scenes", "synthetic-scenes", "Synthetic-Scenes", False, "normal"),
        BenchmarkSpec(
            "synthetic-scenes-lo", "synthetic-scenes", "synthetic-scenes", "Synthetic-Scenes-Lo", False, "lo"
        ),
    ]
}


def get_benchmark(name: str) -> BenchmarkSpec:
    if name not in BENCHMARKS:
        raise ValueError(f"get_benchmark: benchmark expected one of {sorted(BENCHMARKS)}, got {name!r}")
    return BENCHMARKS[name]


def build_dataset(
    spec: BenchmarkSpec,
    data_root: str | None,
    rotated: bool = False,
    data_cfg=None,
    scenes: Sequence[str] | None = None,
    benchmarks_dir: str | None = None,
):
    """The benchmark's fixed test set (a map-style dataset of pair dicts, deterministic order).

    Real benchmarks read ``data_root`` in the layouts of :mod:`oaaformer.data` (``data_cfg``:
    the evaluation config's ``data`` section, whose ``data_dir`` / ``metadata_dir`` point
    elsewhere); the synthetic ones are the seeded built-in test sets and need no files.
    3DMatch / 3DLoMatch keep the listed pairs whose two fragments exist (``dataset.coverage``:
    scene -> (pairs kept, pairs listed)), of ``scenes`` only when given, with the benchmark files
    of ``benchmarks_dir`` when given.
    """
    data_dir = getattr(data_cfg, "data_dir", None)
    metadata_dir = getattr(data_cfg, "metadata_dir", None)
    if spec.protocol == "3dmatch":
        from oaaformer.data.threedmatch import ThreeDMatch

        return ThreeDMatch(
            data_root,
            split="test",
            benchmark=spec.title,
            rotated=rotated,
            data_dir=data_dir,
            metadata_dir=metadata_dir,
            benchmarks_dir=benchmarks_dir,
            scenes=list(scenes) if scenes else None,
            skip_missing=True,
        )
    if spec.protocol == "kitti":
        from oaaformer.data.kitti import KittiOdometry

        return KittiOdometry(data_root, split="test", metadata_dir=metadata_dir)
    if spec.protocol == "modelnet":
        from oaaformer.data.modelnet import ModelNet

        return ModelNet(data_root, split="test", overlap=spec.overlap)
    from oaaformer.data.synthetic import benchmark_dataset

    return benchmark_dataset(spec.name)  # the fixed, seeded synthetic test sets

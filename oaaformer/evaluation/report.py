"""Printed tables in the paper's layouts (its Tables 1-6) and the JSON / CSV writers."""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from oaaformer.io.atomic import atomic_write

__all__ = ["format_table", "coverage_lines", "write_json", "write_csv", "csv_paths", "UNTRAINED_LABEL"]

UNTRAINED_LABEL = "UNTRAINED (smoke mode)"


def _pct(v) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100.0 * v:.1f}"


def _num(v, fmt: str) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def _columns(protocol: str, s: Mapping[str, Any]) -> list[tuple[str, str]]:
    """(header, formatted value) pairs, in the paper's column order for the protocol."""
    if protocol == "kitti":
        return [
            ("RTE (cm)", _num(s.get("rte_cm"), ".1f")),
            ("RRE (deg)", _num(s.get("rre"), ".2f")),
            ("RR (%)", _pct(s.get("rr"))),
        ]
    if protocol in ("modelnet", "synthetic-objects"):
        cols = [
            ("RRE (deg)", _num(s.get("rre_iso"), ".3f")),
            ("RTE", _num(s.get("rte_iso"), ".3f")),
            ("CD", _num(s.get("cd"), ".5f")),
        ]
        if protocol == "synthetic-objects":
            cols += [("FMR (%)", _pct(s.get("fmr"))), ("IR (%)", _pct(s.get("ir"))), ("RR (%)", _pct(s.get("rr")))]
        return cols
    cols = []
    if "pop" in s:
        cols.append(("POP (%)", _pct(s.get("pop"))))
    if "pir" in s:
        cols.append(("PIR (%)", _pct(s.get("pir"))))
    return cols + [("FMR (%)", _pct(s.get("fmr"))), ("IR (%)", _pct(s.get("ir"))), ("RR (%)", _pct(s.get("rr")))]


def _grid(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]

    def fmt(cells):
        return "  ".join(str(c).ljust(w) if i == 0 else str(c).rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    lines = [fmt(header), "  ".join("-" * w for w in widths)]
    return lines + [fmt(r) for r in rows]


def format_table(result: Mapping[str, Any]) -> str:
    """The human-readable report of one run (the paper's layout for its protocol)."""
    s = result["summary"]
    protocol = result["protocol"]
    lines: list[str] = []
    if result.get("untrained"):
        lines.append(f"*** {UNTRAINED_LABEL}: freshly initialised model, numbers are meaningless ***")
    lines.append(
        f"{result['method_label']}  |  {result['benchmark_title']}  |  estimator {result['estimator']}"
        f"  |  #samples {result['samples']}  |  {s.get('num_pairs', 0)} pairs"
        + ("  (partial: --max-pairs)" if result.get("partial") else "")
    )
    cols = _columns(protocol, s)
    if protocol in ("3dmatch", "synthetic-scenes"):
        # T-main layout: metric rows, one benchmark column
        lines += _grid(["Metric", result["benchmark_title"]], [[h, v] for h, v in cols])
        per = s.get("per_scene", {})
        if len(per) > 1:
            keys = [k for k in ("fmr", "ir", "rr", "pir", "pop") if any(k in d for d in per.values())]
            lines.append("")
            lines += _grid(
                ["Scene"] + [k.upper() + " (%)" for k in keys],
                [[sc] + [_pct(d.get(k)) for k in keys] for sc, d in per.items()],
            )
    else:
        # KITTI / ModelNet layout: one row per method
        lines += _grid(["Method"] + [h for h, _ in cols], [[result["method_label"]] + [v for _, v in cols]])
    coverage = result.get("coverage")
    if coverage:
        lines.append("")
        lines += coverage_lines(coverage)
    bands = s.get("rr_by_overlap")
    if bands:
        lines.append(
            "RR by GT overlap:  "
            + "  |  ".join(
                f"[{b['low']:.1f}, {b['high']:.1f}{']' if b['high'] >= 1.0 else ')'} "  # the last band is closed
                f"{b['pairs']} pairs {_pct(b['rr'])} %"
                for b in bands
            )
        )
    if result.get("errors"):
        lines.append(
            f"!!! {len(result['errors'])} pair(s) failed with an error and count as failed registrations "
            f"(see 'errors' in the JSON)"
        )
    t = result["timing"]
    lines.append("")
    stage = "FPFH" if result.get("method") == "fpfh" else "model"
    data_s, model_s, pose_s = _num(t.get("data_s"), ".3f"), _num(t.get("model_s"), ".3f"), _num(t.get("pose_s"), ".4f")
    hits, runs = result["cache"]["hits"], result["cache"]["model_runs"]
    lines.append(
        f"Time per pair (s, mean):  data {data_s}  |  {stage} {model_s}  |  pose {pose_s}   "
        f"({stage} cache: {hits:d} hits, {runs:d} runs)"
    )
    if t.get("cached_model_s") is not None and result["cache"]["hits"]:
        lines.append(
            "  ({} time of the run that filled the cache: {} s/pair)".format(stage, _num(t["cached_model_s"], ".3f"))
        )
    return "\n".join(lines)


def coverage_lines(coverage: Sequence[Mapping[str, Any]]) -> list[str]:
    """``<scene>: <evaluated> of <listed> pairs`` per scene (pairs whose fragments were absent, or
    beyond --max-pairs, were not evaluated)."""
    out = ["Pairs evaluated per scene (of the benchmark's):"]
    for c in coverage:
        note = ""
        if c["available"] == 0:
            note = "  (fragments absent)"
        elif c["evaluated"] < c["available"]:
            note = f"  ({c['available']} with both fragments; --max-pairs)"
        elif c["available"] < c["listed"]:
            note = f"  ({c['listed'] - c['available']} without both fragments)"
        out.append(f"  {c['scene']}: {c['evaluated']} of {c['listed']} pairs{note}")
    tot = [sum(c[k] for c in coverage) for k in ("evaluated", "listed")]
    out.append(f"  total: {tot[0]} of {tot[1]} pairs")
    return out


def _clean(obj):
    """NaN / inf -> None, tuples -> lists, numpy scalars -> Python (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        try:
            obj = obj.item()
        except (ValueError, AttributeError):
            pass
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, "w", suffix="", newline="") as fh:
        fh.write(text)


def write_json(path: os.PathLike, result: Mapping[str, Any]) -> Path:
    path = Path(path)
    _atomic_write(path, json.dumps(_clean(result), indent=2, sort_keys=False) + "\n")
    return path


def csv_paths(json_path: os.PathLike) -> tuple[Path, Path, Path]:
    """``(summary, per-pair, per-scene)`` CSVs next to the JSON: ``<stem>.csv``,
    ``<stem>_pairs.csv`` and ``<stem>_scenes.csv``."""
    p = Path(json_path)
    return p.with_suffix(".csv"), p.with_name(p.stem + "_pairs.csv"), p.with_name(p.stem + "_scenes.csv")


def _csv_text(header: list[str], rows: list[Mapping[str, Any]]) -> str:
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=header, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if v is None else v) for k, v in _clean(dict(r)).items()})
    return buf.getvalue()


def write_csv(json_path: os.PathLike, result: Mapping[str, Any]) -> tuple[Path, Path, Path]:
    """Summary CSV (one row: run identity + every summary metric), per-pair CSV (every per-pair
    metric and the estimate) and per-scene CSV (the per-scene values the means are taken over)."""
    summary_path, pairs_path, scenes_path = csv_paths(json_path)
    s = {k: v for k, v in result["summary"].items() if k not in ("per_scene", "rr_by_overlap")}
    ident = {
        k: result[k]
        for k in (
            "benchmark",
            "rotated",
            "method",
            "estimator",
            "samples",
            "config_name",
            "weights",
            "untrained",
            "version",
            "git_sha",
        )
    }
    t = {f"time_{k}": v for k, v in result["timing"].items()}
    row = {**ident, **s, **t}
    _atomic_write(summary_path, _csv_text(list(row), [row]))
    pairs = result.get("pairs", [])
    header: list[str] = []
    for r in pairs:
        for k in r:
            if k not in header:
                header.append(k)
    flat = [
        {
            **r,
            "key3": " ".join(map(str, r["key3"])) if "key3" in r else "",
            "transform_est": " ".join(f"{v:.9g}" for row in r["transform_est"] for v in row)
            if r.get("transform_est") is not None
            else "",
        }
        for r in pairs
    ]
    _atomic_write(pairs_path, _csv_text(header, flat))
    per_scene = result["summary"].get("per_scene", {})
    scene_rows = [{"scene": sc, **vals} for sc, vals in per_scene.items()]
    scene_header = ["scene"] + sorted({k for r in scene_rows for k in r if k != "scene"})
    _atomic_write(scenes_path, _csv_text(scene_header, scene_rows))
    return summary_path, pairs_path, scenes_path


def format_combined(results: Sequence[Mapping[str, Any]]) -> str:
    """One table over several runs (e.g. T-main: 3DMatch / 3DMatch-rot / 3DLoMatch / 3DLoMatch-rot,
    or the #samples and estimator tables), grouped by protocol: scene benchmarks get one column
    per run (metric rows), KITTI / ModelNet one row per run."""
    if not results:
        raise ValueError("format_combined: results expected at least one result, got none")
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for r in results:
        groups.setdefault(r["protocol"], []).append(r)
    blocks: list[str] = []
    for protocol, rs in groups.items():

        def vary(key, rs=rs):
            return len({str(r.get(key)) for r in rs}) > 1

        def name(r):
            parts = [r["benchmark_title"]]
            if vary("method_label"):
                parts.append(r["method_label"])
            elif vary("estimator"):
                parts.append(r["estimator"])
            if vary("samples"):
                parts.append(str(r["samples"]))
            return " / ".join(parts)

        lines: list[str] = []
        if any(r.get("untrained") for r in rs):
            lines.append(f"*** includes {UNTRAINED_LABEL} runs: their numbers are meaningless ***")
        if protocol in ("3dmatch", "synthetic-scenes"):
            cols = [_columns(protocol, r["summary"]) for r in rs]
            headers = [h for h, _ in cols[0]]
            for c in cols[1:]:
                headers += [h for h, _ in c if h not in headers]
            table = [[h] + [dict(c).get(h, "-") for c in cols] for h in headers]
            table.append(["Pose time (s)"] + [_num(r["timing"].get("pose_s"), ".4f") for r in rs])
            lines.append(rs[0]["method_label"] if not vary("method_label") else "")
            lines += _grid(["Metric"] + [name(r) for r in rs], table)
        else:
            cols = [_columns(protocol, r["summary"]) for r in rs]
            lines += _grid(
                ["Method", "Benchmark"] + [h for h, _ in cols[0]] + ["Pose time (s)"],
                [
                    [r["method_label"], r["benchmark_title"]]
                    + [v for _, v in c]
                    + [_num(r["timing"].get("pose_s"), ".4f")]
                    for r, c in zip(rs, cols)
                ],
            )
        blocks.append("\n".join(ln for ln in lines if ln != ""))
    return "\n\n".join(blocks)

"""Compare two evaluations of the same test pairs: registration recall of each, the pairs only one
of them registers, and an exact two-sided sign test on those discordant pairs (McNemar's exact
test), so that a gap between two models or two arms of an ablation is read with its uncertainty.

    python -m oaaformer.eval --benchmark synthetic-lo --weights A.pth --out runs/e/a.json ...
    python -m oaaformer.eval --benchmark synthetic-lo --weights B.pth --out runs/e/b.json ...
    python tools/compare_pairs.py runs/e/a_pairs.csv runs/e/b_pairs.csv --labels A B

Pairs are matched by ``scene_id`` (one id per pair); both files must hold the same pairs, or
``--first N`` compares the first N rows of each (e.g. a 200-pair run against a 400-pair one). The
RR interval is Clopper-Pearson at 95 %.

Where the files carry them, two more views of the same pairs: the pose errors (RRE, RTE) on the
pairs both register, with the median of each and Wilcoxon's signed-rank test on the paired
differences (two arms that register the same pairs may still differ in how accurately), and
the RR of each per band of ground-truth overlap.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np
from scipy.stats import binomtest, wilcoxon

from oaaformer.metrics import OVERLAP_BANDS, recall_by_overlap

ERROR_COLUMNS = ("rre", "rte")


def read_rows(path: Path, first: int | None = None) -> dict[str, dict[str, str]]:
    """``<out>_pairs.csv`` of ``python -m oaaformer.eval`` -> {scene_id: row} (its first ``first``
    rows only, if given)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if first is not None:
        if len(rows) < first:
            raise ValueError(f"compare_pairs: --first {first}, but {path} holds {len(rows)} pairs")
        rows = rows[:first]
    if not rows or "scene_id" not in rows[0] or "rr" not in rows[0]:
        raise ValueError(
            f"compare_pairs: {path} is not a per-pair CSV of oaaformer.eval (expected columns scene_id and rr)"
        )
    by_id = {}
    for row in rows:
        if row["scene_id"] in by_id:
            raise ValueError(f"compare_pairs: {path} lists pair {row['scene_id']!r} twice")
        by_id[row["scene_id"]] = row
    return by_id


def outcomes(rows: dict[str, dict[str, str]]) -> dict[str, bool]:
    """{scene_id: row} -> {scene_id: registered}."""
    return {k: float(row["rr"]) > 0.5 for k, row in rows.items()}


def read_outcomes(path: Path, first: int | None = None) -> dict[str, bool]:
    """``<out>_pairs.csv`` -> {scene_id: registered}."""
    return outcomes(read_rows(path, first))


def paired_errors(a: dict[str, dict[str, str]], b: dict[str, dict[str, str]], columns=ERROR_COLUMNS) -> dict[str, dict]:
    """Per error column, on the pairs both register: their number, each side's median, the
    fraction where A's error is lower, and the two-sided Wilcoxon signed-rank p-value (exact for
    small samples without ties, as scipy chooses). Columns a file lacks are left out."""
    both = [k for k in a if k in b and float(a[k]["rr"]) > 0.5 and float(b[k]["rr"]) > 0.5]
    out = {}
    for col in columns:
        if col not in next(iter(a.values())) or col not in next(iter(b.values())):
            continue
        x = np.array([float(a[k][col]) for k in both])
        y = np.array([float(b[k][col]) for k in both])
        p = float(wilcoxon(x, y).pvalue) if len(both) and np.any(x != y) else 1.0
        out[col] = {
            "pairs": len(both),
            "median_a": float(np.median(x)) if len(both) else float("nan"),
            "median_b": float(np.median(y)) if len(both) else float("nan"),
            "a_lower": float(np.mean(x < y)) if len(both) else float("nan"),
            "p_wilcoxon": p,
        }
    return out


def rr_by_overlap(a: dict[str, dict[str, str]], b: dict[str, dict[str, str]], bands=OVERLAP_BANDS) -> list[dict]:
    """RR of each side per band of the ``overlap`` column (:func:`oaaformer.metrics.recall_by_overlap`;
    empty bands are left out; no rows if the files lack the column)."""
    first = next(iter(a.values()))
    if "overlap" not in first:
        return []
    ids = list(a)
    overlaps = [float(a[k]["overlap"]) for k in ids]
    side_a = recall_by_overlap(overlaps, [float(a[k]["rr"]) for k in ids], bands)
    side_b = recall_by_overlap(overlaps, [float(b[k]["rr"]) for k in ids], bands)
    return [
        {"low": x["low"], "high": x["high"], "pairs": x["pairs"], "rr_a": x["rr"], "rr_b": y["rr"]}
        for x, y in zip(side_a, side_b)
    ]


def compare(a: dict[str, bool], b: dict[str, bool]) -> dict:
    """Paired outcomes -> counts, each RR with its 95 % interval, and the sign-test p-value."""
    if a.keys() != b.keys():
        only = sorted(a.keys() ^ b.keys())
        raise ValueError(
            f"compare_pairs: the two evaluations cover different pairs ({len(only)} in one only, e.g. {only[:3]})"
        )
    n = len(a)
    only_a = sum(a[k] and not b[k] for k in a)
    only_b = sum(b[k] and not a[k] for k in a)
    both = sum(a[k] and b[k] for k in a)
    discordant = only_a + only_b
    p = binomtest(only_a, discordant, 0.5).pvalue if discordant else 1.0
    out = {
        "pairs": n,
        "both": both,
        "only_a": only_a,
        "only_b": only_b,
        "neither": n - both - discordant,
        "p_sign_test": float(p),
    }
    for name, hits in (("a", both + only_a), ("b", both + only_b)):
        ci = binomtest(hits, n).proportion_ci(0.95, method="exact")
        out[f"rr_{name}"] = hits / n
        out[f"rr_{name}_ci"] = (float(ci.low), float(ci.high))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", type=Path, help="first <out>_pairs.csv")
    p.add_argument("b", type=Path, help="second <out>_pairs.csv")
    p.add_argument("--labels", nargs=2, default=("A", "B"))
    p.add_argument("--first", type=int, default=None, metavar="N", help="compare the first N pairs of each file")
    args = p.parse_args(argv)
    if args.first is not None and args.first < 1:
        p.error(f"--first must be a positive number of pairs, got {args.first}")
    try:
        rows_a, rows_b = read_rows(args.a, args.first), read_rows(args.b, args.first)
        r = compare(outcomes(rows_a), outcomes(rows_b))
    except (OSError, ValueError) as e:
        print(e, file=sys.stderr)
        return 2
    la, lb = args.labels
    for key, label in (("a", la), ("b", lb)):
        low, high = r[f"rr_{key}_ci"]
        print(
            f"{label}: RR {100 * r[f'rr_{key}']:.1f} % (95 % CI {100 * low:.1f}-{100 * high:.1f}) on {r['pairs']} pairs"
        )
    print(
        f"both {r['both']}, only {la} {r['only_a']}, only {lb} {r['only_b']}, neither {r['neither']}; "
        f"exact sign test on the discordant pairs: p = {r['p_sign_test']:.3g}"
    )
    for col, e in paired_errors(rows_a, rows_b).items():
        print(
            f"{col} on the {e['pairs']} pairs both register: median {la} {e['median_a']:.4g}, "
            f"{lb} {e['median_b']:.4g}; {la} lower on {100 * e['a_lower']:.1f} %; "
            f"Wilcoxon signed-rank p = {e['p_wilcoxon']:.3g}"
        )
    for band in rr_by_overlap(rows_a, rows_b):
        print(
            f"overlap [{band['low']:.2f}, {band['high']:.2f}): {band['pairs']} pairs, "
            f"RR {la} {100 * band['rr_a']:.1f} %, {lb} {100 * band['rr_b']:.1f} %"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Compare two evaluations of the same test pairs: registration recall of each, the pairs only one
of them registers, and an exact two-sided sign test on those discordant pairs (McNemar's exact
test), so that a gap between two models or two arms of an ablation is read with its uncertainty.

    python -m oaaformer.eval --benchmark synthetic-lo --weights A.pth --out runs/e/a.json ...
    python -m oaaformer.eval --benchmark synthetic-lo --weights B.pth --out runs/e/b.json ...
    python tools/compare_pairs.py runs/e/a_pairs.csv runs/e/b_pairs.csv --labels A B

Pairs are matched by ``scene_id`` (one id per pair); both files must hold the same pairs, or
``--first N`` compares the first N rows of each (e.g. a 200-pair run against a 400-pair one). The
RR interval is Clopper-Pearson at 95 %.
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

from scipy.stats import binomtest


def read_outcomes(path: Path, first: int | None = None) -> dict[str, bool]:
    """``<out>_pairs.csv`` of ``python -m oaaformer.eval`` -> {scene_id: registered} (its first
    ``first`` rows only, if given)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if first is not None:
        if len(rows) < first:
            raise ValueError(f"compare_pairs: --first {first}, but {path} holds {len(rows)} pairs")
        rows = rows[:first]
    if not rows or "scene_id" not in rows[0] or "rr" not in rows[0]:
        raise ValueError(f"compare_pairs: {path} is not a per-pair CSV of oaaformer.eval "
                         f"(expected columns scene_id and rr)")
    outcomes = {}
    for row in rows:
        if row["scene_id"] in outcomes:
            raise ValueError(f"compare_pairs: {path} lists pair {row['scene_id']!r} twice")
        outcomes[row["scene_id"]] = float(row["rr"]) > 0.5
    return outcomes


def compare(a: dict[str, bool], b: dict[str, bool]) -> dict:
    """Paired outcomes -> counts, each RR with its 95 % interval, and the sign-test p-value."""
    if a.keys() != b.keys():
        only = sorted(a.keys() ^ b.keys())
        raise ValueError(f"compare_pairs: the two evaluations cover different pairs "
                         f"({len(only)} in one only, e.g. {only[:3]})")
    n = len(a)
    only_a = sum(a[k] and not b[k] for k in a)
    only_b = sum(b[k] and not a[k] for k in a)
    both = sum(a[k] and b[k] for k in a)
    discordant = only_a + only_b
    p = binomtest(only_a, discordant, 0.5).pvalue if discordant else 1.0
    out = {"pairs": n, "both": both, "only_a": only_a, "only_b": only_b, "neither": n - both - discordant,
           "p_sign_test": float(p)}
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
        r = compare(read_outcomes(args.a, args.first), read_outcomes(args.b, args.first))
    except (OSError, ValueError) as e:
        print(e, file=sys.stderr)
        return 2
    la, lb = args.labels
    for key, label in (("a", la), ("b", lb)):
        low, high = r[f"rr_{key}_ci"]
        print(f"{label}: RR {100 * r[f'rr_{key}']:.1f} % (95 % CI {100 * low:.1f}-{100 * high:.1f}) on {r['pairs']} pairs")
    print(f"both {r['both']}, only {la} {r['only_a']}, only {lb} {r['only_b']}, neither {r['neither']}; "
          f"exact sign test on the discordant pairs: p = {r['p_sign_test']:.3g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

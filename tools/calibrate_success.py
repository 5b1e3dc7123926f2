#!/usr/bin/env python
"""How well the API's success flag separates registered from failed pairs on a validation split.

For each validation pair (network records as `tools/tune_pose.py` makes and caches them): the
pose of ``--estimator``, whether it meets the config's RR thresholds, and its support margin
(`oaaformer.registration.confidence.support_margin`, the signal of `RegisterResult.success`, with
the API's exclusion and FSR as the competing estimator). Then, per margin threshold, how many
failures it flags, how many successes it flags by mistake, and the precision of ``success``;
beside an inlier-ratio rule (>= 20 inliers and ratio >= 5 %).
The estimated-overlap check of the API needs the dense clouds, which records do not keep, so it
is left out here. Not a test; results go to docs/benchmarks.md ("A success signal").

    python tools/calibrate_success.py --weights scenes --pairs 24 --records runs/tau13/val_tau0.03.pth
    python tools/calibrate_success.py --weights objects --overlap lo --pairs 200 --records runs/val_lo200.pth
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # tune_pose, also when imported by the tests
from oaaformer.registration.estimate import ESTIMATORS

from tune_pose import cache_key, load_records, registered, save_records, validation_records

THRESHOLDS = (1.5, 1.75, 2.0, 2.25, 2.5, 3.0)


def pair_signals(rec, estimator: str, pose_cfg, eval_cfg, exclusion: float):
    """``(registered, support margin, old-rule success)`` of one record."""
    from oaaformer.evaluation.pose import estimate, select_top
    from oaaformer.registration.confidence import support_margin

    T = estimate(estimator, dict(select_top(rec, 5000), transform_gt=rec["transform_gt"]), pose_cfg)
    radius = float(pose_cfg.acceptance_radius)
    n = len(rec["corr_scores"])

    def solve(keep):
        rest = {k: v[keep] for k, v in rec.items() if hasattr(v, "shape") and v.shape[:1] == (n,)}
        return estimate("fsr", select_top(rest, 5000), pose_cfg)

    sm = support_margin(rec["src_corr_points"], rec["ref_corr_points"], T, solve, radius, exclusion)
    return registered(T, rec, eval_cfg), sm.margin, bool(sm.num_inliers >= 20 and sm.num_inliers >= 0.05 * n)


def flag_table(ok: np.ndarray, flagged_by: dict) -> str:
    """Markdown rows: rule, failures flagged, successes flagged, precision of success=True."""
    rows = ["| rule | failures flagged | successes flagged | precision of `success` |", "|---|---:|---:|---:|"]
    for name, flag in flagged_by.items():
        kept = ok[~flag]
        precision = f"{100 * kept.mean():.1f} %" if len(kept) else "-"
        rows.append(f"| {name} | {flag[~ok].sum()} / {(~ok).sum()} | {flag[ok].sum()} / {ok.sum()} | {precision} |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", required=True, help="bundled name, checkpoint or exported weights")
    ap.add_argument("--overlap", default=None, help="validation setting (default: the config's data.overlap)")
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument("--estimator", default="fsr", choices=ESTIMATORS)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", dest="overrides")
    ap.add_argument("--records", default=None, help="cache of the network records (shared with tune_pose)")
    args = ap.parse_args()

    import oaaformer
    from oaaformer.config.loader import apply_overrides
    from oaaformer.pretrained import weights_path
    from oaaformer.registration.confidence import MIN_SUPPORT_MARGIN, SUPPORT_EXCLUSION

    model = oaaformer.load_model(args.weights, device="cpu")
    model.cfg = cfg = apply_overrides(model.cfg, args.overrides)
    overlap = args.overlap or cfg.data.overlap
    weights_file = str(weights_path(args.weights, "calibrate_success"))
    key = cache_key(weights_file, overlap, args.pairs, args.overrides) if args.records else None
    records = load_records(args.records, key)
    if records is None:
        records = validation_records(model, cfg, overlap, args.pairs)
        save_records(args.records, key, records)
    signals = [pair_signals(r, args.estimator, cfg.pose, cfg.eval, SUPPORT_EXCLUSION) for r in records]
    ok = np.array([s[0] for s in signals])
    margin = np.array([s[1] for s in signals])
    old = np.array([s[2] for s in signals])
    print(f"{len(records)} validation pairs ({cfg.name}, overlap {overlap}), {args.estimator}: {ok.sum()} registered")
    flagged_by = {"inlier ratio >= 5 % and >= 20 inliers": ~old}
    for th in THRESHOLDS:
        mark = " (the API's)" if th == MIN_SUPPORT_MARGIN else ""
        flagged_by[f"support margin >= {th:g}{mark}"] = margin < th
    print(flag_table(ok, flagged_by))
    for name, sel in (("registered", ok), ("failed", ~ok)):
        if sel.any():
            print(f"margins of the {name} pairs: " + " ".join(f"{m:.2f}" for m in np.sort(margin[sel])))


if __name__ == "__main__":
    main()
